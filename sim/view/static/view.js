// The page of `swarm view`: polls /api/data ten times a second and draws the formation (SVG), the graph (SVG),
// the table and the time plots (plots.js, canvas). A finished run is fetched once and drawn at the slider's time.
"use strict";

const TOKEN = new URLSearchParams(location.hash.slice(1)).get("token");
const TRAIL_S = 10, WINDOW_S = 30, POLL_MS = 150, PLOT_MS = 500, STALE_S = 3, SILENT_S = 1;
const SVG = "http://www.w3.org/2000/svg";
const KNOBS = ["drop", "delay_ms", "jitter_ms", "weight_scale", "cut_s", "duplicate", "reorder", "corrupt"];
const ERROR_TITLES = ["formation error |x_i - xi_0 - Delta_i|", "leader state error |xi_hat_i - xi_0|",
  "dynamics error |S_hat_i - S_0|", "displacement error |Delta_hat_i - Delta_i|"];
let meta = null, seq = 0, state = null, latestT = 0, endT = 0, playing = false;
const byAgent = new Map();
const updateTimes = [];
let plots = null;

function el(tag, attrs, parent) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
  if (parent) parent.appendChild(node);
  return node;
}

// A keyed set of an SVG's children, updated in place frame to frame (rebuilding them at every update costs the
// browser several times the CPU: style, layout and paint of every node again).
function scene(svg) {
  if (!svg.keyed) svg.keyed = new Map();
  const seen = new Set();
  return {
    put(key, tag, attrs, text, parent) {
      let node = svg.keyed.get(key);
      if (!node) { node = document.createElementNS(SVG, tag); (parent || svg).appendChild(node); svg.keyed.set(key, node); }
      for (const [k, v] of Object.entries(attrs)) { const value = String(v); if (node.getAttribute(k) !== value) node.setAttribute(k, value); }
      if (text !== undefined && node.textContent !== text) node.textContent = text;
      seen.add(key);
      return node;
    },
    done() { for (const [key, node] of svg.keyed) if (!seen.has(key)) { node.remove(); svg.keyed.delete(key); } },
  };
}

function setText(node, text) { if (node.textContent !== text) node.textContent = text; }

function firstAtOrAfter(list, t) {
  let lo = 0, hi = list.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (list[mid].t < t) lo = mid + 1; else hi = mid; }
  return lo;
}

function fmt(v, digits) {
  if (v === null || v === undefined || !Number.isFinite(v)) return "-";
  return Math.abs(v) >= 1e-2 && Math.abs(v) < 1e4 ? v.toFixed(digits === undefined ? 3 : digits) : v.toExponential(2);
}

function ingest(samples) {
  for (const s of samples) {
    if (!byAgent.has(s.agent)) byAgent.set(s.agent, []);
    const list = byAgent.get(s.agent);
    if (list.length && list[list.length - 1].t > s.t) {  // a restarted follower: keep time order
      let k = list.length; while (k > 0 && list[k - 1].t > s.t) k -= 1; list.splice(k, 0, s);
    } else list.push(s);
    latestT = Math.max(latestT, s.t);
    if (list.length > 20000) list.splice(0, list.length - 20000);
  }
}

function at(list, t) {  // the last sample at or before t
  let lo = 0, hi = list.length - 1, best = null;
  while (lo <= hi) { const mid = (lo + hi) >> 1; if (list[mid].t <= t) { best = list[mid]; lo = mid + 1; } else hi = mid - 1; }
  return best;
}

function cursorT() { return meta.source === "replay" ? Number(document.getElementById("slider").value) : latestT; }

function buildPlots() {
  const parent = document.getElementById("plots");
  plots = { errors: ERROR_TITLES.map((title) => new TimePlot(parent, title + " (log)", { log: true })), inputs: [] };
  const f = meta.followers[0];
  for (let j = 0; j < f.input_lower.length; j += 1) {
    const bounds = [...new Set(meta.followers.flatMap((a) => [a.input_lower[j], a.input_upper[j]]))];
    plots.inputs.push(new TimePlot(parent, `input u_${j} against its bounds (dashed)`, { bounds }));
  }
  plots.solve = new TimePlot(parent, "MPC solve time (ms); red: fallback", {});
}

function drawPlots(t0, t1, cursor) {
  const windows = [...byAgent.entries()].map(([agent, list]) => [agent, list.slice(firstAtOrAfter(list, t0), firstAtOrAfter(list, t1 + 1e-9))]);
  const series = (pick) => windows.map(([agent, list]) => ({ agent, points: list.map((s) => [s.t, pick(s)]) }));
  plots.errors.forEach((p, k) => p.draw(series((s) => s.err[k]), t0, t1, cursor));
  plots.inputs.forEach((p, j) => p.draw(series((s) => s.u[j]), t0, t1, cursor));
  const marks = [];
  for (const [, list] of windows) for (const s of list) if (s.fallback) marks.push({ t: s.t, v: s.solve_ms || 0 });
  plots.solve.draw(series((s) => s.solve_ms), t0, t1, cursor, marks);
}

function fitter(points, width, height, margin) {  // equal-aspect map of world (a, b) to the SVG's box
  let a0 = Infinity, a1 = -Infinity, b0 = Infinity, b1 = -Infinity;
  for (const [a, b] of points) {
    if (!Number.isFinite(a) || !Number.isFinite(b)) continue;
    a0 = Math.min(a0, a); a1 = Math.max(a1, a); b0 = Math.min(b0, b); b1 = Math.max(b1, b);
  }
  if (!Number.isFinite(a0)) { a0 = -1; a1 = 1; b0 = -1; b1 = 1; }
  const span = Math.max(a1 - a0, b1 - b0, 1.0);
  const scale = Math.min((width - 2 * margin) / span, (height - 2 * margin) / span);
  const ca = (a0 + a1) / 2, cb = (b0 + b1) / 2;
  return { x: (a) => width / 2 + (a - ca) * scale, y: (b) => height / 2 - (b - cb) * scale, scale };
}

function drawFormation(id, project, cursor) {
  const svg = document.getElementById(id);
  const sc = scene(svg);
  const now = [], all = [];
  for (const [agent, list] of byAgent.entries()) {
    const s = at(list, cursor);
    if (!s) continue;
    const trail = list.slice(firstAtOrAfter(list, cursor - TRAIL_S), firstAtOrAfter(list, cursor + 1e-9));
    now.push({ agent, s, trail });
    for (const q of trail) { all.push(project(q.pos)); all.push(project(q.slot)); }
    all.push(project(s.leader));
  }
  const m = fitter(all, 400, 300, 24);
  sc.put("scale", "text", { x: 6, y: 292, "font-size": 10, fill: "#7b8794" }, `1 m = ${m.scale.toFixed(0)} px`);
  for (const { agent, trail } of now) {
    const pts = trail.map((q) => project(q.pos)).filter(([a, b]) => Number.isFinite(a) && Number.isFinite(b))
      .map(([a, b]) => `${m.x(a).toFixed(1)},${m.y(b).toFixed(1)}`).join(" ");
    sc.put(`trail${agent}`, "polyline", { class: "trail", "data-agent": agent, points: pts, fill: "none", stroke: colorOf(agent),
      "stroke-opacity": 0.45, "stroke-width": 1.5 });
  }
  for (const { agent, s } of now) {
    const [pa, pb] = project(s.pos), [sa, sb] = project(s.slot);
    const px = m.x(pa).toFixed(1), py = m.y(pb).toFixed(1), qx = m.x(sa).toFixed(1), qy = m.y(sb).toFixed(1);
    sc.put(`link${agent}`, "line", { x1: px, y1: py, x2: qx, y2: qy, stroke: colorOf(agent), "stroke-opacity": 0.6 });
    sc.put(`slot${agent}`, "rect", { class: "slot", "data-agent": agent, x: (qx - 5).toFixed(1), y: (qy - 5).toFixed(1),
      width: 10, height: 10, fill: "none", stroke: colorOf(agent), "stroke-width": 1.5 });
    sc.put(`follower${agent}`, "circle", { class: "follower", "data-agent": agent, cx: px, cy: py, r: 6, fill: colorOf(agent) });
    sc.put(`label${agent}`, "text", { class: "follower-label", x: (Number(px) + 8).toFixed(1), y: (Number(py) - 6).toFixed(1),
      fill: colorOf(agent) }, String(agent));
  }
  if (now.length) {
    const [la, lb] = project(now[0].s.leader);
    const x = m.x(la), y = m.y(lb);
    sc.put("leader", "path", { class: "leader", d: `M${x.toFixed(1)},${(y - 7).toFixed(1)} L${(x + 6).toFixed(1)},${y.toFixed(1)} ` +
      `L${x.toFixed(1)},${(y + 7).toFixed(1)} L${(x - 6).toFixed(1)},${y.toFixed(1)} Z`, fill: "#111" });
  }
  sc.done();
  svg.dataset.followers = String(now.length);
}

function edgeFaults(edge) {  // the proxy's description of an edge -> a short text of what is in force
  const parts = [];
  if (!edge) return parts;
  if (edge.runtime_weight_scale !== undefined && Math.abs(edge.runtime_weight_scale - 1) > 1e-12) parts.push(`scale=${edge.runtime_weight_scale}`);
  const net = edge.network_now;
  if (net) {
    if (net.cut) parts.push("cut");
    for (const k of KNOBS) if (net[k] !== undefined && net[k] !== 0 && net[k] !== false && net[k] !== null) parts.push(`${k}=${net[k]}`);
  }
  return parts;
}

// A finished run: the runtime faults in force at t, replayed from its fault events (set merges into what the edge
// has, clear removes it, "all" is every edge, a cut lasts cut_s from its event).
function replayedFaults(t) {
  const byEdge = new Map();
  for (const e of (state && state.events) || []) {
    if (!(Number(e.t_s) <= t) || !Array.isArray(e.edges)) continue;
    for (const name of e.edges) {
      if (e.op === "clear") byEdge.delete(name);
      else if (e.op === "set") byEdge.set(name, { ...(byEdge.get(name) || {}), ...(e.changes || {}), since: Number(e.t_s) });
    }
  }
  const out = new Map();
  for (const [name, c] of byEdge) {
    const net = {};
    for (const k of KNOBS) if (k !== "weight_scale" && k !== "cut_s" && c[k] !== undefined) net[k] = c[k];
    if (c.cut_s !== undefined && t < c.since + c.cut_s) net.cut = true;
    out.set(name, { runtime_weight_scale: c.weight_scale === undefined ? 1 : c.weight_scale, network_now: net });
  }
  return out;
}

function agentRows() {
  const rows = new Map();
  const launcher = state && state.launcher;
  if (launcher && Array.isArray(launcher.agents)) for (const r of launcher.agents) rows.set(r.agent, r);
  return rows;
}

function drawGraph(cursor) {
  const svg = document.getElementById("graph");
  const sc = scene(svg);
  const defs = sc.put("defs", "defs", {});
  const marker = sc.put("marker", "marker", { id: "arrow", viewBox: "0 0 10 10", refX: 18, refY: 5, markerWidth: 6, markerHeight: 6, orient: "auto" }, undefined, defs);
  sc.put("arrowhead", "path", { d: "M0,0 L10,5 L0,10 z", fill: "#52606d" }, undefined, marker);
  const ids = [0, ...meta.followers.map((f) => f.id)];
  const pos = new Map();
  ids.forEach((id, k) => {
    const angle = -Math.PI / 2 + (2 * Math.PI * k) / ids.length;
    pos.set(id, [200 + 110 * Math.cos(angle), 150 + 110 * Math.sin(angle)]);
  });
  const proxyEdges = new Map();
  if (state && state.faults && Array.isArray(state.faults.edges)) for (const e of state.faults.edges) proxyEdges.set(e.edge, e);
  const replayed = meta.source === "replay" ? replayedFaults(cursor) : null;
  const rows = agentRows();
  for (const e of meta.edges) {
    const [x1, y1] = pos.get(e.source), [x2, y2] = pos.get(e.target);
    const head = byAgent.has(e.target) ? at(byAgent.get(e.target), cursor) : null;
    const proxy = proxyEdges.get(e.name);
    let weight = head && head.weights ? head.weights[e.name] : null;
    if (meta.source === "live" && proxy) weight = proxy.weight_now;
    const faults = edgeFaults(replayed ? replayed.get(e.name) : proxy);
    const silent = meta.source === "live" && head && head.silent_s !== null && head.silent_s > SILENT_S;
    const sourceDown = e.source !== 0 && rows.has(e.source) && rows.get(e.source).state !== "live";
    const stale = Boolean(silent || sourceDown || faults.includes("cut"));
    const g = sc.put(`edge${e.name}`, "g", { class: "edge" + (faults.length ? " faulty" : "") + (stale ? " stale" : ""), "data-edge": e.name,
      "data-weight": weight === null || weight === undefined ? "" : weight, "data-fault": faults.join(","), "data-stale": stale ? "1" : "0" });
    sc.put(`edge${e.name}/line`, "line", { x1, y1, x2, y2, "marker-end": "url(#arrow)" }, undefined, g);
    const tx = x1 + (x2 - x1) * 0.45, ty = y1 + (y2 - y1) * 0.45 - 3;
    sc.put(`edge${e.name}/text`, "text", { x: tx.toFixed(1), y: ty.toFixed(1) },
      `${fmt(weight, 2)}${faults.length ? " " + faults.join(" ") : ""}${stale ? " stale" : ""}`, g);
  }
  for (const id of ids) {
    const [x, y] = pos.get(id);
    const row = rows.get(id);
    let down = false, label = id === 0 ? "leader" : "";
    if (id === 0 && state && state.launcher && state.launcher.processes && state.launcher.processes.leader) down = !state.launcher.processes.leader.running;
    if (row) { down = row.state !== "live" && row.state !== "starting"; label = row.vehicle || ""; }
    const g = sc.put(`node${id}`, "g", { class: "node" + (down ? " down" : ""), "data-node": id, "data-state": row ? row.state : "" });
    sc.put(`node${id}/c`, "circle", { cx: x.toFixed(1), cy: y.toFixed(1), r: 13, fill: id === 0 ? "#cbd2d9" : colorOf(id) }, undefined, g);
    sc.put(`node${id}/id`, "text", { x: x.toFixed(1), y: (y + 4).toFixed(1) }, String(id), g);
    sc.put(`node${id}/mode`, "text", { x: x.toFixed(1), y: (y + 26).toFixed(1), "font-size": 9 },
      label.length > 34 ? label.slice(0, 34) + "..." : label, g);
  }
  sc.done();
}

const TABLE_COLUMNS = ["id", "state", "vehicle", "t", "ferr", "lerr", "derr", "perr", "solve", "fallbacks"];

function drawTable(cursor) {
  const body = document.querySelector("#agents tbody");
  const rows = agentRows();
  for (const f of meta.followers) {
    let tr = body.querySelector(`tr[data-agent="${f.id}"]`);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.agent = String(f.id);
      for (const name of TABLE_COLUMNS) { const td = document.createElement("td"); td.className = name; tr.appendChild(td); }
      body.appendChild(tr);
    }
    const list = byAgent.get(f.id) || [];
    const s = at(list, cursor);
    const row = rows.get(f.id) || {};
    let fallbacks = 0;
    for (let k = 0, end = firstAtOrAfter(list, cursor + 1e-9); k < end; k += 1) if (list[k].fallback) fallbacks += 1;
    const cells = [f.id, row.state || (meta.source === "replay" ? "logged" : "-"), row.vehicle || "-",
      s ? s.t.toFixed(2) : "-", ...(s ? s.err.map((v) => fmt(v)) : ["-", "-", "-", "-"]),
      s ? fmt(s.solve_ms, 2) : "-", String(fallbacks)];
    cells.forEach((text, k) => {
      const td = tr.children[k];
      setText(td, String(text));
      if (k === 1) { const cls = "state state-" + String(text).split(" ")[0]; if (td.className !== cls) td.className = cls; }
    });
  }
}

function missing() {
  const out = [];
  if (meta.source === "live") {
    if (!state) return ["no answer from the view's server"];
    const l = state.launcher;
    if (!l || state.launcher_age_s > STALE_S) out.push("the launcher is not answering (the run ended, or its router is down)");
    if (!state.faults || state.faults_age_s > STALE_S) out.push("the proxy is not answering");
    if (l && l.processes) for (const [name, p] of Object.entries(l.processes)) if (!p.running) out.push(`${name} is down (restarts ${p.restarts})${p.gave_up ? ": given up" : ""}`);
    if (l && l.agents) for (const r of l.agents) if (r.state !== "live") out.push(`follower ${r.agent}: ${r.state}${r.age_s ? `, last report ${r.age_s.toFixed(1)} s ago` : ""}`);
    for (const [agent, age] of Object.entries(state.heard_age_s || {})) if (age > STALE_S) out.push(`no status from follower ${agent} for ${age.toFixed(1)} s`);
    for (const g of document.querySelectorAll("#graph g.edge[data-stale='1']")) out.push(`link ${g.dataset.edge} is stale`);
  } else if (state && state.summary) {
    const s = state.summary;
    if (s.complete === false) out.push("the run's results are incomplete (summary.json: completeness)");
    for (const [name, p] of Object.entries(s.processes || {})) {
      if (p && p.gave_up_reason) out.push(`${name}: given up (${p.gave_up_reason})`);
      else if (p && p.restarts) out.push(`${name}: restarted ${p.restarts} time(s)`);
    }
  }
  return out;
}

let lastRender = 0, lastPlot = 0;

function render() {
  lastRender = performance.now();
  const cursor = cursorT();
  const clock = document.getElementById("clock");
  setText(clock, `t = ${cursor.toFixed(2)} s`);
  clock.dataset.t = cursor.toFixed(3);
  if (state && state.launcher && state.launcher.mode) document.getElementById("mode").textContent = state.launcher.mode;
  drawFormation("top", (p) => [-p[1], p[0]], cursor);
  drawFormation("side", (p) => [p[0], p[2]], cursor);
  drawGraph(cursor);
  drawTable(cursor);
  const t0 = meta.source === "replay" ? 0 : Math.max(0, cursor - WINDOW_S);
  const t1 = meta.source === "replay" ? Math.max(endT, 1e-3) : Math.max(cursor, t0 + 1);
  // The time plots are redrawn at most every PLOT_MS (live): nine software-rastered canvases are most of what the
  // page costs the machine (docs/view.md, "What a viewer costs"); the numbers above them update at every poll.
  if (meta.source === "replay" || performance.now() - lastPlot >= PLOT_MS) {
    lastPlot = performance.now();
    drawPlots(t0, t1, meta.source === "replay" ? cursor : null);
  }
  const lost = missing();
  const box = document.getElementById("missing");
  box.dataset.count = String(lost.length);
  setText(box, lost.length ? "missing: " + lost.join("; ") : "");
  const shown = ((state && state.events) || []).filter((e) => meta.source !== "replay" || e.t_s <= cursor);
  const events = document.getElementById("events");
  if (events.dataset.shown !== String(shown.length)) {
    events.replaceChildren();
    for (const e of shown) {
      const li = document.createElement("li");
      li.textContent = `t=${Number(e.t_s).toFixed(2)} s ${e.op} ${(e.edges || []).join(",")} ${JSON.stringify(e.changes || {})}`;
      events.appendChild(li);
    }
    events.dataset.shown = String(shown.length);
  }
}

function noteUpdate() {
  const now = performance.now();
  updateTimes.push(now);
  while (updateTimes.length && updateTimes[0] < now - 2000) updateTimes.shift();
  const hz = updateTimes.length / 2;
  const u = document.getElementById("updates");
  u.dataset.hz = hz.toFixed(1);
  u.dataset.total = String(Number(u.dataset.total || 0) + 1);
  u.textContent = `${hz.toFixed(1)} updates/s`;
}

async function poll() {
  try {
    const reply = await fetch(`/api/data?since=${seq}`, { cache: "no-store" });
    const data = await reply.json();
    ingest(data.samples);
    seq = data.seq;
    state = data.state;
    if (data.samples.length) noteUpdate();
    // Nothing new: once a second; a hidden tab draws nothing (it costs the machine only the poll).
    if (!document.hidden && (data.samples.length || performance.now() - lastRender > 1000)) render();
    if (meta.source === "replay" && data.samples.length) return poll();  // page on until everything is here
  } catch (err) {
    state = null;
    render();
  }
  if (meta.source === "live") setTimeout(poll, POLL_MS);
  else finishReplay();
}

function finishReplay() {
  endT = 0;
  for (const list of byAgent.values()) if (list.length) endT = Math.max(endT, list[list.length - 1].t);
  const slider = document.getElementById("slider");
  slider.max = String(endT);
  slider.step = String(meta.mpc_period_s);
  slider.value = String(endT);
  let count = 0;
  for (const list of byAgent.values()) count += list.length;
  setText(document.getElementById("updates"), `${count} samples`);
  render();
}

async function sendFault(request) {
  const result = document.getElementById("fault-result");
  try {
    const reply = await fetch("/api/fault", { method: "POST", headers: { "Content-Type": "application/json", "X-Swarm-Token": TOKEN }, body: JSON.stringify(request) });
    const data = await reply.json();
    result.className = data.ok ? "" : "error";
    result.textContent = data.ok ? `${request.op} ${request.edge}: done at t = ${Number(data.t_s).toFixed(2)} s` : `refused: ${data.error}`;
    if (data.ok && state) { state.faults = data; state.faults_age_s = 0; render(); }
  } catch (err) {
    result.className = "error"; result.textContent = `failed: ${err}`;
  }
}

function buildFaultForm() {
  document.getElementById("fault-card").hidden = false;
  const select = document.getElementById("fault-edge");
  for (const name of [...meta.edges.map((e) => e.name), "all"]) {
    const o = document.createElement("option"); o.value = name; o.textContent = name; select.appendChild(o);
  }
  document.getElementById("fault-set").addEventListener("click", () => {
    const request = { op: "set", edge: select.value };
    for (const k of KNOBS) { const v = document.getElementById("fault-" + k).value; if (v !== "") request[k] = Number(v); }
    sendFault(request);
  });
  document.getElementById("fault-clear").addEventListener("click", () => sendFault({ op: "clear", edge: select.value }));
  document.getElementById("fault-clear-all").addEventListener("click", () => sendFault({ op: "clear", edge: "all" }));
}

async function start() {
  meta = await (await fetch("/api/meta", { cache: "no-store" })).json();
  document.getElementById("run").textContent = `${meta.scenario} / ${meta.run}`;
  document.getElementById("source").textContent = meta.source === "live" ? "live" : "finished run";
  document.getElementById("mode").textContent = meta.mode || "-";
  const access = document.getElementById("access");
  if (meta.source === "live" && meta.writable && TOKEN) { access.textContent = "admin: faults"; access.classList.add("write"); buildFaultForm(); }
  buildPlots();
  if (meta.source === "replay") {
    document.getElementById("replay").hidden = false;
    const slider = document.getElementById("slider");
    slider.addEventListener("input", () => { document.getElementById("slider-t").textContent = `${Number(slider.value).toFixed(2)} s`; render(); });
    document.getElementById("play").addEventListener("click", () => {
      playing = !playing;
      if (playing && Number(slider.value) >= endT) slider.value = "0";
      const step = () => {
        if (!playing) return;
        slider.value = String(Math.min(endT, Number(slider.value) + meta.mpc_period_s));
        render();
        if (Number(slider.value) >= endT) playing = false; else setTimeout(step, meta.mpc_period_s * 1000);
      };
      step();
    });
  }
  poll();
}

start();
