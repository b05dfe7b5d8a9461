# The whole swarm on one Docker host. First its credentials (once per swarm; the router's
# ACL is made for the scenario's agent ids and the swarm id):
#
#   swarm credentials paper-8 --out deploy/secrets --compose
#   docker compose -f deploy/docker-compose.yml -f deploy/secrets/compose.agents.yml up --build
#
# (SWARM_SCENARIO and SWARM_ID must be the ones the credentials were made for; SWARM_SECRETS
# names another folder than deploy/secrets.) Without them nothing joins the router: it admits
# only the users in secrets/credentials.txt, each allowed only its own keys.
#
# Dashboard: http://127.0.0.1:8000 (published on loopback only; unless SWARM_DASHBOARD_TOKEN
# is set, the token is generated into a file whose path `docker compose logs dashboard`
# shows: `docker compose exec dashboard cat <path>`). Run report:
# `docker compose cp coordinator:/data/reports/report.json .`. See deploy/README.md.
#
# Every service is a zenoh client of `router` with an explicit endpoint (tcp/router:7447),
# multicast scouting off, logged in with its own client file (SWARM_ZENOH_CONFIG, mounted
# read-only from the secrets folder). The `agent` service is the template of the agents:
# compose.agents.yml scales it to 0 and runs one agent-<id> service per id, each with only
# its own credentials. The plan datagram path runs as the scorecard flies it: `relay`
# (swarm relay, beside the upstream router, which has none; the relay key plan.key) fans out
# the agents' signed plan datagrams (agents and coordinator: --plan-relay relay:7449, each
# with its own key plan-<user>.key, so none can sign in another's name), and
# each agent reaches its drone in the sim over the sim's vehicle link (--vehicle-connect
# tcp/sim:7450), the stand-in for a drone's onboard link. tests/test_deploy.py runs these
# very commands as local processes and flies paper-4 with them; the scorecard's
# compose-loss50 row (swarm faults, docs/faults.md) flies them under 50 % loss.

x-router-healthy: &router-healthy
  router:
    condition: service_healthy

x-relayed: &relayed
  router:
    condition: service_healthy
  relay:
    condition: service_healthy

x-swarm: &swarm
  image: bvc-swarm:${SWARM_IMAGE_TAG:-latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  init: true
  restart: unless-stopped
  networks: [swarm]
  environment:
    SWARM_HEALTH_TCP: "router:7447"
    SWARM_ZENOH_CONFIG: "/run/swarm/zenoh.json5"
    # the process's plan datagram key (mounted only where it is used: the relay's plan.key,
    # the coordinator's and each agent's own plan-<user>.key)
    SWARM_PLAN_KEY_FILE: "/run/swarm/plan.key"
    # Prometheus metrics on this port inside the swarm network (never published): set
    # SWARM_METRICS_PORT=9464 with the `metrics` profile; empty: off
    SWARM_METRICS_PORT: "${SWARM_METRICS_PORT:-}"
    SWARM_METRICS_HOST: "0.0.0.0"
  healthcheck:
    # the router accepts a TCP connection (see the HEALTHCHECK note in deploy/Dockerfile)
    test: ["CMD", "python", "-c", "import os,socket; h,p=os.environ['SWARM_HEALTH_TCP'].rsplit(':',1); socket.create_connection((h,int(p)),2).close()"]
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 20s
  cpus: 0.5
  mem_limit: 384m

services:
  router:
    # upstream zenohd, same release as the eclipse-zenoh Python package in constraints.txt
    image: eclipse/zenoh:1.10.2
    # the router's config with the ACL and its credentials dictionary (swarm credentials)
    command: ["-c", "/etc/zenoh/swarm/router.json5"]
    volumes:
      - ${SWARM_SECRETS:-./secrets}:/etc/zenoh/swarm:ro
    init: true
    restart: unless-stopped
    networks: [swarm]
    environment:
      RUST_LOG: "info"
    healthcheck:
      # busybox nc of the alpine-based image: the listen port accepts connections
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 5s
    cpus: 0.5
    mem_limit: 128m

  relay:
    <<: *swarm
    # the plan relay alone (the upstream router has none): UDP inside the swarm network
    command: ["relay", "--listen", "0.0.0.0:7449"]
    environment:
      SWARM_PLAN_KEY_FILE: "/run/swarm/plan.key"
      SWARM_METRICS_PORT: "${SWARM_METRICS_PORT:-}"
      SWARM_METRICS_HOST: "0.0.0.0"
    volumes:
      - ${SWARM_SECRETS:-./secrets}/plan.key:/run/swarm/plan.key:ro
    healthcheck:
      # a process holds the relay's UDP port
      test: ["CMD", "swarm", "relay", "--check", "0.0.0.0:7449"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 5s
    mem_limit: 128m

  sim:
    <<: *swarm
    depends_on: *router-healthy
    # --vehicle-listen: the drones' onboard links (each agent commands only its own drone
    # there: router-vehicle.json5, with the swarm's credentials dictionary)
    command: ["sim", "${SWARM_SCENARIO:-paper-8}", "--swarm-id", "${SWARM_ID:-default}",
              "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447",
              "--vehicle-listen", "tcp/0.0.0.0:7450"]
    environment:
      SWARM_HEALTH_TCP: "127.0.0.1:7450"  # its vehicle link accepts connections
      SWARM_ZENOH_CONFIG: "/run/swarm/zenoh.json5"
      SWARM_VEHICLE_CONFIG: "/run/swarm/router-vehicle.json5"
      SWARM_METRICS_PORT: "${SWARM_METRICS_PORT:-}"
      SWARM_METRICS_HOST: "0.0.0.0"
    volumes:
      - ${SWARM_SECRETS:-./secrets}/client-sim.json5:/run/swarm/zenoh.json5:ro
      - ${SWARM_SECRETS:-./secrets}/router-vehicle.json5:/run/swarm/router-vehicle.json5:ro
      - ${SWARM_SECRETS:-./secrets}/credentials.txt:/etc/zenoh/swarm/credentials.txt:ro
    cpus: 1.0
    mem_limit: 512m

  coordinator:
    <<: *swarm
    depends_on: *relayed
    command: ["coordinator", "${SWARM_SCENARIO:-paper-8}", "--swarm-id", "${SWARM_ID:-default}",
              "--json", "/data/reports/report.json", "--wait-timeout", "600",
              "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447",
              "--plan-relay", "relay:7449"]
    # exits 0 after a successful run and stays down; a failed run is retried
    restart: on-failure:3
    volumes:
      - reports:/data/reports
      - ${SWARM_SECRETS:-./secrets}/client-coordinator.json5:/run/swarm/zenoh.json5:ro
      - ${SWARM_SECRETS:-./secrets}/plan-coordinator.key:/run/swarm/plan.key:ro

  dashboard:
    <<: *swarm
    depends_on: *router-healthy
    # (Prometheus scrapes it as http://dashboard:8000/metrics: that name is allowed)
    command: ["dashboard", "--host", "0.0.0.0", "--port", "8000",
              "--allowed-origins", "http://dashboard:8000",
              "--swarm-id", "${SWARM_ID:-default}", "--report-dir", "/data/reports",
              "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447"]
    environment:
      SWARM_HEALTH_TCP: "127.0.0.1:8000"
      SWARM_ZENOH_CONFIG: "/run/swarm/zenoh.json5"
      SWARM_DASHBOARD_TOKEN: "${SWARM_DASHBOARD_TOKEN:-}"
      SWARM_METRICS_PORT: ""  # its metrics are at /metrics on its own port
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - reports:/data/reports:ro
      - ${SWARM_SECRETS:-./secrets}/client-dashboard.json5:/run/swarm/zenoh.json5:ro

  agent:
    <<: *swarm
    # the template of compose.agents.yml's agent-<id> services (which add the dependencies
    # on router, relay and sim: compose cannot extend a service that has one, and mount the
    # agent's client file and plan-agent-<id>.key); on its own (--id auto: claims the lowest free id) it
    # has no credentials, so the router refuses it
    command: ["agent", "--id", "auto",
              "--scenario", "${SWARM_SCENARIO:-paper-8}", "--swarm-id", "${SWARM_ID:-default}",
              "--zenoh-mode", "client", "--zenoh-connect", "tcp/router:7447", "--lease", "2",
              "--vehicle-connect", "tcp/sim:7450", "--plan-relay", "relay:7449"]
    deploy:
      replicas: ${SWARM_AGENTS:-8}

  # the `metrics` profile: `SWARM_METRICS_PORT=9464 docker compose -f ... --profile metrics
  # up`; Grafana on http://127.0.0.1:3000, read-only, its data source and the swarm's
  # dashboard provisioned from deploy/metrics/
  prometheus:
    image: prom/prometheus:v3.1.0
    profiles: [metrics]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=7d"]
    volumes:
      - ./metrics/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      # the agents' targets, written by `swarm credentials --compose`
      - ${SWARM_SECRETS:-./secrets}/prometheus-agents.json:/etc/prometheus/agents.json:ro
    restart: unless-stopped
    networks: [swarm]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 5s
      retries: 3
    cpus: 0.5
    mem_limit: 512m

  grafana:
    image: grafana/grafana:11.4.0
    profiles: [metrics]
    depends_on: [prometheus]
    environment:
      # read-only: viewers without a login (on loopback, as the dashboard's read pages),
      # no login form and no basic auth, so nobody can sign in to change what is
      # provisioned from deploy/metrics/
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: "Viewer"
      GF_AUTH_DISABLE_LOGIN_FORM: "true"
      GF_AUTH_BASIC_ENABLED: "false"
      GF_USERS_ALLOW_SIGN_UP: "false"
    ports:
      - "127.0.0.1:3000:3000"
    volumes:
      - ./metrics/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./metrics/grafana/dashboards:/var/lib/grafana/dashboards:ro
    restart: unless-stopped
    networks: [swarm]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 3
    cpus: 0.5
    mem_limit: 256m

networks:
  swarm: {}

volumes:
  reports: {}
