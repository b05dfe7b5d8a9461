// Swarm dashboard page: one WebSocket (snapshots at ~10 Hz, reconnect with backoff), one
// requestAnimationFrame render loop for the canvases, throttled in-place DOM updates for the
// table and the alerts. Units: metres, seconds. State for tests: window.__swarm.
"use strict";

(() => {
  const S = (window.__swarm = {
    snap: null,          // newest snapshot (see docs/dashboard.md)
    frames: 0,           // snapshots received
    connected: false,    // WebSocket open
    reconnects: 0,
    selected: null,      // selected agent id
    drawn: {},           // id -> {x, y, z, seq, top: [px, py], side: [px, py]} (CSS px)
    history: [],         // [{t, d}] minimum distance over time
    renders: 0,
    lastPost: null,      // {url, status, body} of the last control request
  });

  const $ = (id) => document.getElementById(id);
  const canvases = { top: $("top"), side: $("side"), dist: $("dist") };
  const tokenInput = $("token");
  const TOKEN_KEY = "swarm-dashboard-token";
  const HISTORY_S = 60;
  let dirty = true;

  // ------------------------------------------------------------------ colours
  const colourOf = new Map();
  function colour(id) {
    let c = colourOf.get(id);
    if (!c) {
      const h = (colourOf.size * 137.508 + 210) % 360;
      c = { solid: `hsl(${h.toFixed(0)} 72% 42%)`, fill: `hsl(${h.toFixed(0)} 72% 42% / 0.13)` };
      colourOf.set(id, c);
    }
    return c;
  }

  // ------------------------------------------------------------------ B-splines
  // Clamped uniform knots on [0, T], as agent/bspline.py: degree+1 repeated knots at each end.
  function knots(n, p, T) {
    const k = [];
    for (let i = 0; i < p; i++) k.push(0);
    const segs = n - p;
    for (let i = 0; i <= segs; i++) k.push((T * i) / segs);
    for (let i = 0; i < p; i++) k.push(T);
    return k;
  }
  // de Boor: position [m] of the spline with control points ctrl (n x 3) at time t [s].
  function evalSpline(ctrl, p, T, t, kn) {
    const n = ctrl.length;
    const U = kn || knots(n, p, T);
    t = Math.min(Math.max(t, 0), T);
    let k = p;
    while (k < n - 1 && t >= U[k + 1]) k++;
    const d = [];
    for (let j = 0; j <= p; j++) d.push(ctrl[j + k - p].slice());
    for (let r = 1; r <= p; r++) {
      for (let j = p; j >= r; j--) {
        const i = j + k - p;
        const den = U[i + p - r + 1] - U[i];
        const a = den > 0 ? (t - U[i]) / den : 0;
        for (let c = 0; c < 3; c++) d[j][c] = (1 - a) * d[j - 1][c] + a * d[j][c];
      }
    }
    return d[p];
  }
  S.evalSpline = evalSpline;

  function samplePlan(plan, nowNs, count) {
    const T = plan.horizon_s;
    const tau = Math.max(0, (nowNs - plan.t0_ns) / 1e9);
    const U = knots(plan.ctrl_pts_m.length, plan.degree, T);
    const pts = [];
    for (let i = 0; i <= count; i++) {
      const t = tau + ((T - tau) * i) / count;
      pts.push(evalSpline(plan.ctrl_pts_m, plan.degree, T, t, U));
    }
    return pts;
  }

  // ------------------------------------------------------------------ world <-> canvas
  let world = null; // {min: [x, y, z], max: [x, y, z]}
  function updateWorld(snap) {
    if (snap.bounds) {
      world = { min: snap.bounds.min_m.slice(), max: snap.bounds.max_m.slice() };
      return;
    }
    for (const a of snap.agents) {
      for (const p of [a.position_m, a.goal_m]) {
        if (!p) continue;
        if (!world) world = { min: [p[0] - 1, p[1] - 1, 0], max: [p[0] + 1, p[1] + 1, p[2] + 1] };
        for (let c = 0; c < 3; c++) {
          world.min[c] = Math.min(world.min[c], p[c] - 0.5);
          world.max[c] = Math.max(world.max[c], p[c] + 0.5);
        }
      }
    }
  }
  const AXES = { top: [0, 1], side: [0, 2] };
  function viewTransform(view) {
    const cv = canvases[view];
    const w = cv.clientWidth, h = cv.clientHeight, m = 28;
    const [ax, ay] = AXES[view];
    const wmin = world ? world.min : [-2, -2, 0], wmax = world ? world.max : [2, 2, 2];
    const sx = (w - 2 * m) / (wmax[ax] - wmin[ax]);
    const sy = (h - 2 * m) / (wmax[ay] - wmin[ay]);
    const s = Math.max(1e-6, Math.min(sx, sy));
    const ox = (w - s * (wmax[ax] - wmin[ax])) / 2, oy = (h - s * (wmax[ay] - wmin[ay])) / 2;
    return {
      s, ax, ay, wmin, wmax,
      to: (p) => [ox + (p[ax] - wmin[ax]) * s, h - oy - (p[ay] - wmin[ay]) * s],
      from: (px, py) => [wmin[ax] + (px - ox) / s, wmin[ay] + (h - oy - py) / s],
    };
  }
  S.topToCanvas = (x, y) => viewTransform("top").to([x, y, 0]);
  S.sideToCanvas = (x, z) => viewTransform("side").to([x, 0, z]);

  function fit(cv) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(cv.clientWidth * dpr), h = Math.round(cv.clientHeight * dpr);
    if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
    const ctx = cv.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, cv.clientWidth, cv.clientHeight);
    return ctx;
  }

  // ------------------------------------------------------------------ drawing
  function message(ctx, cv, text) {
    ctx.fillStyle = "#6b6b70";
    ctx.font = "16px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.fillText(text, cv.clientWidth / 2, cv.clientHeight / 2);
    ctx.textAlign = "left";
  }

  function drawBounds(ctx, T) {
    const a = T.to(T.wmin), b = T.to(T.wmax);
    ctx.strokeStyle = "#c8c8cc";
    ctx.lineWidth = 1;
    ctx.setLineDash([4, 4]);
    ctx.strokeRect(a[0], b[1], b[0] - a[0], a[1] - b[1]);
    ctx.setLineDash([]);
    // 1 m grid ticks
    ctx.fillStyle = "#9a9aa0";
    ctx.font = "10px system-ui, sans-serif";
    for (let v = Math.ceil(T.wmin[T.ax]); v <= T.wmax[T.ax]; v++) {
      const p = T.to(T.ax === 0 ? [v, T.wmin[1], T.wmin[2]] : [0, v, 0]);
      ctx.fillText(String(v), p[0] - 3, a[1] + 12);
    }
    for (let v = Math.ceil(T.wmin[T.ay]); v <= T.wmax[T.ay]; v++) {
      const q = [T.wmin[0], T.wmin[1], T.wmin[2]];
      q[T.ay] = v;
      const p = T.to(q);
      ctx.fillText(String(v), a[0] - 14, p[1] + 3);
    }
  }

  function drawView(view, snap, closeIds) {
    const cv = canvases[view];
    const ctx = fit(cv);
    if (!S.connected) { message(ctx, cv, "dashboard disconnected: reconnecting…"); return; }
    if (!snap || !snap.has_data) { message(ctx, cv, "no swarm: waiting for data"); return; }
    const T = viewTransform(view);
    drawBounds(ctx, T);
    const rHalf = (snap.r_min_m || 0.3) / 2;
    for (const a of snap.agents) {
      const c = colour(a.id);
      const sel = a.id === S.selected;
      if (a.plan && a.status !== "lost") {
        // control polygon
        ctx.strokeStyle = c.solid;
        ctx.globalAlpha = 0.5;
        ctx.lineWidth = 1;
        ctx.setLineDash([3, 3]);
        ctx.beginPath();
        a.plan.ctrl_pts_m.forEach((p, i) => {
          const q = T.to(p);
          if (i === 0) ctx.moveTo(q[0], q[1]); else ctx.lineTo(q[0], q[1]);
        });
        ctx.stroke();
        ctx.setLineDash([]);
        for (const p of a.plan.ctrl_pts_m) {
          const q = T.to(p);
          ctx.fillStyle = c.solid;
          ctx.fillRect(q[0] - 1.5, q[1] - 1.5, 3, 3);
        }
        ctx.globalAlpha = 1;
        // planned spline from now to the end of the horizon
        ctx.lineWidth = sel ? 2.5 : 1.6;
        ctx.beginPath();
        samplePlan(a.plan, snap.now_ns, 24).forEach((p, i) => {
          const q = T.to(p);
          if (i === 0) ctx.moveTo(q[0], q[1]); else ctx.lineTo(q[0], q[1]);
        });
        ctx.stroke();
      }
      if (a.goal_m) { // goal diamond
        const g = T.to(a.goal_m), r = sel ? 7 : 5;
        ctx.strokeStyle = c.solid;
        ctx.lineWidth = sel ? 2 : 1.3;
        ctx.beginPath();
        ctx.moveTo(g[0], g[1] - r); ctx.lineTo(g[0] + r, g[1]);
        ctx.lineTo(g[0], g[1] + r); ctx.lineTo(g[0] - r, g[1]);
        ctx.closePath();
        ctx.stroke();
      }
      if (!a.position_m) continue;
      const q = T.to(a.position_m);
      // r_min safety circle: radius r_min / 2, so two circles overlap exactly when a pair is
      // closer than r_min
      ctx.beginPath();
      ctx.arc(q[0], q[1], Math.max(2, rHalf * T.s), 0, 2 * Math.PI);
      ctx.fillStyle = closeIds.has(a.id) ? "rgba(198,40,40,0.25)" : c.fill;
      ctx.fill();
      ctx.strokeStyle = closeIds.has(a.id) ? "#c62828" : c.solid;
      ctx.lineWidth = 1;
      ctx.stroke();
      ctx.beginPath();
      ctx.arc(q[0], q[1], sel ? 6 : 4.5, 0, 2 * Math.PI);
      ctx.fillStyle = a.status === "lost" ? "#888" : c.solid;
      ctx.fill();
      if (sel) { ctx.strokeStyle = "#111"; ctx.lineWidth = 2; ctx.stroke(); }
      ctx.fillStyle = "#222";
      ctx.font = sel ? "bold 12px system-ui, sans-serif" : "11px system-ui, sans-serif";
      ctx.fillText(a.id, q[0] + 7, q[1] - 7);
      const d = S.drawn[a.id] || (S.drawn[a.id] = {});
      d.x = a.position_m[0]; d.y = a.position_m[1]; d.z = a.position_m[2];
      d.seq = a.position_seq; // the State's seq (stamps in ns exceed JS's exact integers)
      d[view] = [q[0], q[1]];
    }
  }

  function drawDistance(snap) {
    const cv = canvases.dist;
    const ctx = fit(cv);
    const w = cv.clientWidth, h = cv.clientHeight, ml = 36, mb = 18, mt = 8, mr = 8;
    const rmin = snap && snap.r_min_m ? snap.r_min_m : 0.3;
    const hist = S.history;
    if (hist.length < 2) { message(ctx, cv, S.connected && snap && snap.has_data ? "collecting…" : "no swarm: waiting for data"); return; }
    const tEnd = hist[hist.length - 1].t, tStart = tEnd - HISTORY_S;
    let ymax = rmin * 2;
    for (const p of hist) ymax = Math.max(ymax, p.d);
    ymax = Math.ceil(ymax * 2) / 2;
    const X = (t) => ml + ((t - tStart) / HISTORY_S) * (w - ml - mr);
    const Y = (d) => h - mb - (d / ymax) * (h - mb - mt);
    ctx.strokeStyle = "#ccc"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(ml, mt); ctx.lineTo(ml, h - mb); ctx.lineTo(w - mr, h - mb); ctx.stroke();
    ctx.fillStyle = "#888"; ctx.font = "10px system-ui, sans-serif";
    for (let v = 0; v <= ymax + 1e-9; v += 0.5) ctx.fillText(v.toFixed(1), 6, Y(v) + 3);
    ctx.fillText("-60 s", ml, h - 4); ctx.fillText("now", w - mr - 20, h - 4);
    ctx.strokeStyle = "#c62828"; ctx.setLineDash([5, 4]);
    ctx.beginPath(); ctx.moveTo(ml, Y(rmin)); ctx.lineTo(w - mr, Y(rmin)); ctx.stroke();
    ctx.setLineDash([]);
    ctx.fillStyle = "#c62828"; ctx.fillText(`r_min ${rmin}`, w - mr - 60, Y(rmin) - 3);
    ctx.strokeStyle = "#1565c0"; ctx.lineWidth = 1.5;
    ctx.beginPath();
    let first = true;
    for (const p of hist) {
      if (p.t < tStart) continue;
      if (p.d === null) { first = true; continue; }
      if (first) ctx.moveTo(X(p.t), Y(p.d)); else ctx.lineTo(X(p.t), Y(p.d));
      first = false;
    }
    ctx.stroke();
  }

  function render() {
    const snap = S.snap;
    const closeIds = new Set();
    if (snap) for (const al of snap.alerts) if (al.kind === "too_close") al.agents.forEach((i) => closeIds.add(i));
    drawView("top", snap, closeIds);
    drawView("side", snap, closeIds);
    drawDistance(snap);
    S.renders++;
  }

  function loop() {
    if (dirty) { dirty = false; render(); }
    requestAnimationFrame(loop);
  }

  // ------------------------------------------------------------------ DOM (throttled, in place)
  const rows = new Map(); // id -> {tr, cells: [...]} created once per agent
  let lastDom = 0;
  function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
  // the link to an agent, from what it relays: the age of its newest plan or telemetry [s]
  // (older than 1 s: stale), its vehicle's failsafe, lost once its liveliness is gone
  const linkHealth = (a) => {
    if (a.status === "lost") return { text: `lost ${fmt(a.lost_for_s, 1)} s`, bad: true };
    const ages = [a.plan_age_s, a.telemetry && a.telemetry.age_s].filter((v) => v !== null && v !== undefined);
    if (!ages.length) return { text: "–", bad: false };
    const age = Math.min(...ages);
    const text = `${age > 1 ? "stale" : "ok"} ${age.toFixed(1)} s` + (a.failsafe ? ", vehicle failsafe" : "");
    return { text, bad: age > 1 || a.failsafe };
  };
  const fmt = (v, digits) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));
  // the drone's battery as its agent's telemetry reports it: charge left and voltage; "–"
  // where the vehicle reports none (the sim); red while a low_battery alert names the drone
  const battery = (t) => {
    const charge = t ? t.battery_remaining : null, volts = t ? t.battery_voltage_v : null;
    if ((charge === null || charge === undefined) && (volts === null || volts === undefined)) {
      return { text: "–", title: "no battery reported" };
    }
    const parts = [charge === null || charge === undefined ? null : `${(100 * charge).toFixed(0)} %`,
                   volts === null || volts === undefined ? null : `${volts.toFixed(2)} V`];
    return { text: parts.filter((p) => p).join(", "), title: "charge left, voltage" };
  };

  function updateDom(snap, force) {
    const now = performance.now();
    if (!force && now - lastDom < 250) return;
    lastDom = now;
    const banner = $("banner");
    const waiting = !S.connected || !snap || !snap.has_data;
    banner.classList.toggle("hidden", !waiting);
    setText(banner, !S.connected ? "dashboard disconnected: reconnecting…" : "no swarm: waiting for data");
    const conn = $("conn");
    const linked = S.connected && snap && snap.connected;
    conn.className = "badge " + (linked ? "on" : S.connected ? "idle" : "off");
    setText(conn, !S.connected ? "dashboard offline" : linked ? "live" : "no zenoh link");
    if (!snap) return;
    setText($("swarm-id"), snap.swarm);
    const st = snap.status;
    setText($("run"), st ? `${st.phase}: ${st.arrived}/${st.expected} arrived, ${st.elapsed_s.toFixed(1)} s${st.message ? " — " + st.message : ""}${st.age_s > 3 ? " (coordinator silent)" : ""}` : "no coordinator status");
    // alerts
    const ul = $("alerts");
    const texts = snap.alerts.map((a) => a.kind + "|" + a.text).join("\n");
    if (ul.dataset.texts !== texts) {
      ul.dataset.texts = texts;
      ul.replaceChildren(...(snap.alerts.length ? snap.alerts.map((a) => {
        const li = document.createElement("li");
        li.className = a.kind; li.textContent = a.text; return li;
      }) : [Object.assign(document.createElement("li"), { className: "none", textContent: "none" })]));
    }
    // table
    const tbody = $("agents").tBodies[0];
    const seen = new Set();
    const low = new Set(snap.alerts.filter((al) => al.kind === "low_battery").flatMap((al) => al.agents));
    for (const a of snap.agents) {
      seen.add(a.id);
      let r = rows.get(a.id);
      if (!r) {
        const tr = document.createElement("tr");
        tr.dataset.id = a.id;
        const cells = [];
        for (let i = 0; i < 10; i++) { const td = document.createElement("td"); tr.appendChild(td); cells.push(td); }
        cells[0].className = "sw";
        const sw = document.createElement("span");
        sw.style.background = colour(a.id).solid;
        cells[0].appendChild(sw);
        tr.addEventListener("click", () => select(a.id));
        r = { tr, cells };
        rows.set(a.id, r);
        tbody.appendChild(tr);
      }
      const t = a.telemetry;
      const toGoal = a.position_m && a.goal_m ? Math.hypot(a.position_m[0] - a.goal_m[0], a.position_m[1] - a.goal_m[1], a.position_m[2] - a.goal_m[2]) : null;
      setText(r.cells[1], a.id);
      setText(r.cells[2], a.status + (t && t.arrived ? " ✓" : "") + (a.failsafe ? " (failsafe)" : ""));
      setText(r.cells[3], fmt(a.plan_age_s, 2));
      setText(r.cells[4], t ? fmt(t.qp_ms, 3) : "–");
      setText(r.cells[5], t ? fmt(t.slack_max, 3) : "–");
      setText(r.cells[6], t ? String(t.conflicts) : "–");
      setText(r.cells[7], fmt(toGoal, 2));
      const link = linkHealth(a);
      setText(r.cells[8], link.text);
      r.cells[8].className = link.bad ? "bad" : "";
      const bat = battery(t);
      setText(r.cells[9], bat.text);
      r.cells[9].className = "battery" + (low.has(a.id) ? " bad" : "");
      if (r.cells[9].title !== bat.title) r.cells[9].title = bat.title;
      r.tr.classList.toggle("sel", a.id === S.selected);
      r.tr.classList.toggle("lost", a.status === "lost");
    }
    for (const [id, r] of rows) if (!seen.has(id)) { r.tr.remove(); rows.delete(id); delete S.drawn[id]; }
    const tr = snap.truth;
    setText($("summary"), `${snap.agents.length} agents, ${snap.agents.filter((a) => a.alive).length} alive` +
      (snap.min_distance_m !== null ? `; min distance now ${snap.min_distance_m.toFixed(3)} m` : "") +
      (tr ? `; sim t=${tr.sim_time_s.toFixed(1)} s, min so far ${tr.min_distance_so_far_m === null ? "–" : tr.min_distance_so_far_m.toFixed(3)} m, violations ${tr.violations}` : "") +
      `; frames ${S.frames}`);
    setText($("selected"), S.selected ? `(selected: ${S.selected})` : "");
  }

  // ------------------------------------------------------------------ snapshots
  function onSnapshot(snap) {
    S.snap = snap;
    S.frames++;
    updateWorld(snap);
    const t = snap.now_ns / 1e9;
    const last = S.history[S.history.length - 1];
    if (last && t < last.t) S.history.length = 0; // the dashboard's clock went back
    S.history.push({ t, d: snap.min_distance_m });
    while (S.history.length && S.history[0].t < t - HISTORY_S) S.history.shift();
    if (S.selected && !snap.agents.some((a) => a.id === S.selected)) S.selected = null;
    dirty = true;
    updateDom(snap, false);
  }

  let ws = null, backoff = 500, watchdog = null, lastMessage = 0;
  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    ws = new WebSocket(url);
    ws.onopen = () => { S.connected = true; lastMessage = performance.now(); dirty = true; updateDom(S.snap, true); };
    ws.onmessage = (ev) => {
      backoff = 500;
      lastMessage = performance.now();
      try { onSnapshot(JSON.parse(ev.data)); } catch (e) { console.warn("bad snapshot", e); }
    };
    ws.onclose = () => {
      const was = S.connected;
      S.connected = false;
      ws = null;
      dirty = true;
      updateDom(S.snap, true);
      if (was) S.reconnects++;
      setTimeout(connect, backoff + Math.random() * 200);
      backoff = Math.min(5000, backoff * 2);
    };
    ws.onerror = () => { /* onclose follows and reconnects */ };
  }
  // a connection that stays silent (server frozen, proxy gone) is dropped and reopened
  watchdog = setInterval(() => {
    if (ws && S.connected && performance.now() - lastMessage > 4000) ws.close();
  }, 1000);

  // ------------------------------------------------------------------ control
  function token() { return tokenInput.value.trim(); }
  function say(text, error) {
    const m = $("msg");
    m.textContent = text;
    m.className = "msg" + (error ? " error" : "");
  }
  async function post(url, body) {
    if (!token()) { say("enter the dashboard token first (from the token file the dashboard names when it starts)", true); return null; }
    try {
      const res = await fetch(url, {
        method: "POST",
        headers: { "Content-Type": "application/json", Authorization: "Bearer " + token() },
        body: JSON.stringify(body),
      });
      const data = await res.json().catch(() => ({}));
      S.lastPost = { url, status: res.status, body: data };
      if (!res.ok) {
        const detail = typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail);
        say(`${res.status}: ${res.status === 401 ? "token rejected" : detail}`, true);
        return null;
      }
      return data;
    } catch (e) {
      S.lastPost = { url, status: 0, body: String(e) };
      say("request failed: " + e, true);
      return null;
    }
  }
  function select(id) {
    S.selected = id;
    dirty = true;
    updateDom(S.snap, true);
    if (id) say(`selected ${id}` + (token() ? ": click a point in the top view to send it there" : ""));
  }
  function pick(view, px, py) {
    let best = null, bestD = 14;
    for (const [id, d] of Object.entries(S.drawn)) {
      if (!d[view]) continue;
      const dist = Math.hypot(d[view][0] - px, d[view][1] - py);
      if (dist < bestD) { best = id; bestD = dist; }
    }
    return best;
  }
  function onCanvasClick(ev) {
    const cv = ev.currentTarget, view = cv.dataset.view;
    const r = cv.getBoundingClientRect();
    const px = ev.clientX - r.left, py = ev.clientY - r.top;
    const hit = pick(view, px, py);
    if (hit) { select(hit); return; }
    if (view !== "top" || !S.selected || !S.snap) return;
    const a = S.snap.agents.find((x) => x.id === S.selected);
    if (!a) return;
    const [x, y] = viewTransform("top").from(px, py);
    const z = a.goal_m ? a.goal_m[2] : a.position_m ? a.position_m[2] : 1.0;
    const goal = [Math.round(x * 1000) / 1000, Math.round(y * 1000) / 1000, z];
    post(`/api/agents/${encodeURIComponent(a.id)}/goal`, { goal }).then((res) => {
      if (res) say(`${a.id}: goal set to (${goal.map((v) => v.toFixed(2)).join(", ")}) m`);
    });
  }

  // ------------------------------------------------------------------ start
  S.post = post; // for replay.js
  tokenInput.value = sessionStorage.getItem(TOKEN_KEY) || "";
  tokenInput.addEventListener("input", () => sessionStorage.setItem(TOKEN_KEY, token()));
  for (const b of document.querySelectorAll("button[data-command]")) {
    b.addEventListener("click", () => {
      const command = b.dataset.command;
      post("/api/control", { command }).then((res) => { if (res) say(`sent ${command}`); });
    });
  }
  async function loadScenarios() {
    try {
      const res = await fetch("/api/scenarios");
      const data = await res.json();
      const names = [...data.presets.map((p) => p.name),
                     ...data.files.filter((f) => !f.error).map((f) => f.name),
                     ...data.generators.map((g) => g.pattern.replace(":N:SEED", ":16:1").replace(":N", ":8"))];
      $("scenarios").replaceChildren(...names.map((n) => {
        const o = document.createElement("option");
        o.value = n;
        return o;
      }));
      S.scenarios = names;
    } catch (e) {
      S.scenarios = [];
    }
  }
  $("btn-fly").addEventListener("click", () => {
    const spec = $("scenario").value.trim() || "paper-4";
    post("/api/scenario", { scenario: spec }).then((res) => {
      if (res) say(`flying ${res.started}: its report will be in ${res.report}`);
    });
  });
  loadScenarios();
  canvases.top.addEventListener("click", onCanvasClick);
  canvases.side.addEventListener("click", onCanvasClick);
  window.addEventListener("resize", () => { dirty = true; });
  updateDom(null, true);
  connect();
  requestAnimationFrame(loop);
})();
