// Replay controls (a dashboard serving a recording: `swarm replay FILE.mcap`): a timeline,
// play/pause, the speed and the closest approach from the recorded ground truth, from
// GET /api/replay (polled); changes go to POST /api/replay with the page's token (app.js's
// post). On a live dashboard /api/replay answers null and this section stays hidden.
// State for tests: window.__swarm.replay (the newest GET /api/replay answer).
"use strict";

(() => {
  const S = window.__swarm;
  const $ = (id) => document.getElementById(id);
  const POLL_MS = 200;
  const time = $("replay-time");
  let dragging = false;

  const fmt = (v, digits) => Number(v).toFixed(digits);
  const figure = (f) => (f ? `${fmt(f.distance_m, 3)} m (${f.pair.join("–")})` : "–");
  function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
  function setFigure(el, f) {
    setText(el, figure(f) + (f && el.id === "replay-closest" ? ` at t=${fmt(f.t_s, 2)} s` : ""));
    el.dataset.distance = f ? f.distance_m : "";
    el.dataset.pair = f ? f.pair.join(",") : "";
  }

  function show(r) {
    S.replay = r;
    time.max = r.duration_s;
    if (!dragging) time.value = r.t_s;
    setText($("replay-file"), `${r.file} (swarm ${r.swarm})`);
    setText($("replay-clock"), `t = ${fmt(r.t_s, 2)} / ${fmt(r.duration_s, 2)} s`);
    setText($("replay-play"), r.playing ? "pause" : "play");
    const speed = $("replay-speed");
    if (document.activeElement !== speed && Number(speed.value) !== r.speed) {
      if (![...speed.options].some((o) => Number(o.value) === r.speed)) {
        speed.add(new Option(`${r.speed}×`, String(r.speed)));
      }
      speed.value = String(r.speed);
    }
    setFigure($("replay-closest"), r.closest);
    setFigure($("replay-so-far"), r.so_far);
    setFigure($("replay-now"), r.now);
    const marker = $("replay-marker");
    if (r.closest && r.duration_s > 0) {
      marker.style.display = "block";
      marker.style.left = `calc(8px + (100% - 16px) * ${r.closest.t_s / r.duration_s})`;
    }
  }

  let changes = 0; // POSTs sent: a poll asked before one is stale when it answers
  async function set(body) {
    changes++;
    const r = await S.post("/api/replay", body);
    if (r) show(r);
    return r;
  }

  async function poll() {
    const asked = changes;
    let res, r;
    try {
      res = await fetch("/api/replay");
      r = res.ok ? await res.json() : undefined;
    } catch (e) {
      setTimeout(poll, 1000); // the dashboard is away (app.js says so), or a bad answer
      return;
    }
    if (r === null) return; // a live dashboard
    if (r && asked === changes) {
      $("replay").hidden = false;
      document.body.classList.add("replay-mode");
      show(r);
    }
    setTimeout(poll, POLL_MS);
  }

  $("replay-play").addEventListener("click", () => set({ playing: !(S.replay && S.replay.playing) }));
  $("replay-speed").addEventListener("change", (ev) => set({ speed: Number(ev.target.value) }));
  $("replay-jump").addEventListener("click", () => {
    if (S.replay && S.replay.closest) set({ t: S.replay.closest.t_s, playing: false });
  });
  time.addEventListener("input", () => { dragging = true; });
  time.addEventListener("change", () => {
    dragging = false;
    set({ t: Number(time.value) });
  });
  poll();
})();
