# Scrapes the swarm's services inside the compose network (deploy/docker-compose.yml,
# profile `metrics`): sim, coordinator and the plan relay on SWARM_METRICS_PORT (9464), the dashboard's
# /metrics on 8000, and each agent-<id> service from agents.json (swarm credentials
# --compose writes it next to compose.agents.yml).
global:
  scrape_interval: 5s
  evaluation_interval: 5s
scrape_configs:
  - job_name: sim
    static_configs: [{targets: ["sim:9464"]}]
  - job_name: coordinator
    static_configs: [{targets: ["coordinator:9464"]}]
  - job_name: relay
    static_configs: [{targets: ["relay:9464"]}]
  - job_name: dashboard
    static_configs: [{targets: ["dashboard:8000"]}]
  - job_name: agent
    file_sd_configs: [{files: ["/etc/prometheus/agents.json"]}]
