// brace dashboard: telemetry over a WebSocket into uPlot charts and a top view; REST for commands.
// Everything the page shows comes from /api/v1/telemetry frames (see services/gateway/src/live.rs).

const WINDOW_S = 15;          // plot window, simulated seconds
const $ = (id) => document.getElementById(id);
const MODES = ["idle", "standing", "walking", "recovering", "fallen"];

// Shared with the headless-browser test (dashboard/tests/dashboard.test.mjs) and handy in the console.
const brace = (window.brace = { frames: 0, latencyMs: [], lastFrame: null, charts: {}, connected: false });

// ------------------------------------------------------------------ plots
function series(label, stroke, extra = {}) { return { label, stroke, width: 1.5, ...extra }; }
function makePlot(el, title, seriesList, axes) {
  const opts = {
    width: el.clientWidth || 700, height: 190, title: "",
    scales: { x: { time: false }, ...(axes?.scales || {}) },
    axes: axes?.axes || [{ label: "t (s)" }, { label: title }],
    series: [{ label: "t" }, ...seriesList],
    legend: { live: true },
  };
  const data = [[], ...seriesList.map(() => [])];
  const u = new uPlot(opts, data, el);
  return { u, data };
}

const charts = {
  velocity: makePlot($("plot-velocity"), "m/s", [
    series("vx", "#1f6feb"), series("vy", "#d81b60"),
    series("vx cmd", "#1f6feb", { dash: [6, 4] }), series("vy cmd", "#d81b60", { dash: [6, 4] }),
    series("vy truth", "#f48fb1", { width: 1 }),
  ]),
  attitude: makePlot($("plot-attitude"), "rad, rad/s", [
    series("roll", "#2e7d32"), series("pitch", "#6d4c41"),
    series("roll rate", "#81c784", { width: 1 }), series("pitch rate", "#bcaaa4", { width: 1 }),
  ]),
  forces: makePlot($("plot-forces"), "N", [
    series("left foot", "#3949ab"), series("right foot", "#00897b"),
    series("left hand", "#f4511e"), series("right hand", "#fb8c00"),
  ]),
  mpc: makePlot($("plot-mpc"), "mode", [
    series("mode", "#455a64", { scale: "mode", paths: uPlot.paths.stepped({ align: 1 }) }),
    series("MPC solve (µs)", "#8e24aa", { scale: "us" }),
  ], {
    scales: { mode: { range: [0, 4] }, us: { range: (u, lo, hi) => [0, Math.max(hi || 0, 1000)] } },
    axes: [{ label: "t (s)" },
      { scale: "mode", label: "mode", values: (u, v) => v.map((x) => MODES[x] ?? "") },
      { scale: "us", side: 1, label: "µs", grid: { show: false } }],
  }),
};
brace.charts = charts;
window.addEventListener("resize", () => {
  for (const c of Object.values(charts)) c.u.setSize({ width: c.u.root.parentElement.clientWidth - 4, height: 190 });
});

function clearCharts() { for (const c of Object.values(charts)) for (const s of c.data) s.length = 0; }
function pushPoint(c, values) {
  values.forEach((v, i) => c.data[i].push(v));
  const t0 = values[0] - WINDOW_S;
  let drop = 0;
  while (drop < c.data[0].length && c.data[0][drop] < t0) drop++;
  if (drop) for (const s of c.data) s.splice(0, drop);
}
// Charts redraw at most CHART_HZ (the data keeps every frame): drawing at the display's rate would
// take CPU from a simulator sharing the machine for no visible gain.
const CHART_HZ = 15;
let dirty = false, lastDraw = 0;
function redraw(now) {
  if (dirty && now - lastDraw >= 1000 / CHART_HZ) {
    for (const c of Object.values(charts)) c.u.setData(c.data);
    drawTop();
    dirty = false; lastDraw = now;
  }
  requestAnimationFrame(redraw);
}
requestAnimationFrame(redraw);

// ------------------------------------------------------------------ telemetry
let lastT = -1;
function heading(v, yaw) { const c = Math.cos(yaw), s = Math.sin(yaw); return [c * v[0] + s * v[1], -s * v[0] + c * v[1]]; }
function onFrame(f) {
  brace.frames++;
  if (f.publish_unix_time_s) brace.latencyMs.push(Date.now() - f.publish_unix_time_s * 1000);
  if (brace.latencyMs.length > 20000) brace.latencyMs.splice(0, 10000);
  if (f.t_s < lastT) clearCharts(); // a new run
  lastT = f.t_s;
  const e = f.estimate, tr = f.truth;
  if (f.lidar_points_world_xy_m) lidarPoints = f.lidar_points_world_xy_m;
  brace.lastFrame = f;
  if (e) {
    const yaw = e.rpy_rad[2];
    const w = heading(e.angular_velocity_world_rad_s, yaw);
    pushPoint(charts.velocity, [f.t_s, e.com_velocity_heading_m_s[0], e.com_velocity_heading_m_s[1], f.command[0], f.command[1],
      tr ? tr.com_velocity_heading_m_s[1] : null]);
    pushPoint(charts.attitude, [f.t_s, e.rpy_rad[0], e.rpy_rad[1], w[0], w[1]]);
  }
  const fo = f.forces;
  pushPoint(charts.forces, [f.t_s, fo.left_foot_n, fo.right_foot_n, fo.left_hand_n, fo.right_hand_n]);
  // The recovery mode (reaching, bracing, releasing, stepping) shows as "recovering" while the robot
  // walks; stepping uses no hand.
  const rec = f.recovery && f.recovery.mode !== "walking" ? f.recovery.mode : null;
  const mode = rec && f.mode === "walking" ? "recovering" : f.mode;
  pushPoint(charts.mpc, [f.t_s, Math.max(0, MODES.indexOf(mode)), f.mpc ? f.mpc.solve_us : null]);
  dirty = true;
  const detail = rec === "stepping" ? " (stepping, no hand)" : rec ? ` (${rec}, ${f.recovery.hand} hand)` : "";
  $("mode").textContent = mode + detail + (f.controller ? ` · ${f.controller}` : "");
  $("mode").dataset.mode = mode;
  $("clock").textContent = `t = ${f.t_s.toFixed(2)} s · tick ${f.tick}` + (f.scenario ? ` · ${f.scenario}` : "");
  $("replay").hidden = !f.replay;
  $("fallen").hidden = !f.fallen;
  $("fallen-reason").textContent = f.fallen_reason || "";
  if (f.controller && document.activeElement !== $("controller")) $("controller").value = f.controller;
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/telemetry`);
  ws.onopen = () => { brace.connected = true; $("link").classList.add("on"); };
  ws.onmessage = (m) => { try { onFrame(JSON.parse(m.data)); } catch (err) { console.error(err); } };
  ws.onclose = () => { brace.connected = false; $("link").classList.remove("on"); setTimeout(connect, 1000); };
}
connect();

// ------------------------------------------------------------------ top view
let lidarPoints = [];
const canvas = $("topview");
const ctx = canvas.getContext("2d");
const SCALE = 110; // px per m
function centre() { const e = brace.lastFrame?.estimate; return e ? e.com_world_m : [0, 0, 0]; }
function toPx(p, c) { return [canvas.width / 2 + (p[0] - c[0]) * SCALE, canvas.height / 2 - (p[1] - c[1]) * SCALE]; }
function drawTop() {
  const f = brace.lastFrame, c = centre();
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.strokeStyle = "#eee"; ctx.lineWidth = 1;
  for (let gx = Math.floor(c[0] - 3); gx <= c[0] + 3; gx += 0.5) { const [x] = toPx([gx, 0], c); ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, canvas.height); ctx.stroke(); }
  for (let gy = Math.floor(c[1] - 3); gy <= c[1] + 3; gy += 0.5) { const [, y] = toPx([0, gy], c); ctx.beginPath(); ctx.moveTo(0, y); ctx.lineTo(canvas.width, y); ctx.stroke(); }
  if (!f) return;
  const line = (seg, color, width) => { const a = toPx(seg[0], c), b = toPx(seg[1], c); ctx.strokeStyle = color; ctx.lineWidth = width; ctx.beginPath(); ctx.moveTo(...a); ctx.lineTo(...b); ctx.stroke(); };
  for (const w of f.walls || []) line(w.segment_world_xy_m, "#795548", 5);
  for (const w of f.detected_walls || []) line(w.segment_world_xy_m, "#00acc1", 2);
  ctx.fillStyle = "#9e9e9e";
  for (const p of lidarPoints) { const [x, y] = toPx(p, c); ctx.fillRect(x - 1, y - 1, 2, 2); }
  const e = f.estimate;
  if (e) {
    for (const [foot, on] of [[e.left_foot_world_m, e.left_foot_contact], [e.right_foot_world_m, e.right_foot_contact]]) {
      const [x, y] = toPx(foot, c); ctx.fillStyle = on ? "#3949ab" : "#c5cae9";
      ctx.save(); ctx.translate(x, y); ctx.rotate(-e.rpy_rad[2]); ctx.fillRect(-12, -5, 24, 10); ctx.restore();
    }
    const [x, y] = toPx(e.com_world_m, c);
    ctx.fillStyle = "#d81b60"; ctx.beginPath(); ctx.arc(x, y, 6, 0, 2 * Math.PI); ctx.fill();
    const v = e.com_velocity_world_m_s; ctx.strokeStyle = "#d81b60"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + v[0] * SCALE, y - v[1] * SCALE); ctx.stroke();
  }
  // The bracing hand's target (open square) and, once it touches, its contact point (filled).
  if (f.hand_target_world_m) { const [x, y] = toPx(f.hand_target_world_m, c); ctx.strokeStyle = "#8e24aa"; ctx.lineWidth = 2; ctx.strokeRect(x - 5, y - 5, 10, 10); }
  if (f.recovery && f.recovery.contact_point_world_m) { const [x, y] = toPx(f.recovery.contact_point_world_m, c); ctx.fillStyle = "#8e24aa"; ctx.fillRect(x - 4, y - 4, 8, 8); }
  // The aimed push (dashed) and a push being applied (truth, solid).
  const [cx, cy] = toPx(c, c), a = (+$("push-dir").value * Math.PI) / 180, len = 20 + (+$("push-force").value) * 0.3;
  ctx.setLineDash([5, 4]); ctx.strokeStyle = "#f4511e"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(cx - Math.cos(a) * (len + 10), cy + Math.sin(a) * (len + 10)); ctx.lineTo(cx - Math.cos(a) * 10, cy + Math.sin(a) * 10); ctx.stroke();
  ctx.setLineDash([]);
  const pf = f.truth?.push_force_world_n;
  if (pf && (pf[0] || pf[1])) {
    ctx.lineWidth = 4; ctx.beginPath(); ctx.moveTo(cx - pf[0] * 0.8, cy + pf[1] * 0.8); ctx.lineTo(cx, cy); ctx.stroke();
  }
}
canvas.addEventListener("click", (ev) => {
  const r = canvas.getBoundingClientRect();
  const x = ((ev.clientX - r.left) / r.width) * canvas.width - canvas.width / 2;
  const y = canvas.height / 2 - ((ev.clientY - r.top) / r.height) * canvas.height;
  const deg = Math.round((Math.atan2(y, x) * 180) / Math.PI / 5) * 5;
  $("push-dir").value = deg; showOutputs();
});

// ------------------------------------------------------------------ commands
async function api(method, path, body) {
  const r = await fetch(path, { method, headers: { "content-type": "application/json" }, body: body ? JSON.stringify(body) : undefined });
  const j = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(j.message || `${r.status}`);
  return j;
}
function report(id, text, bad = false) { $(id).textContent = text; $(id).classList.toggle("bad", bad); }
function showOutputs() {
  $("push-dir-out").textContent = `${$("push-dir").value}°`;
  $("push-force-out").textContent = `${$("push-force").value} N`;
  $("vx-out").textContent = `${(+$("vx").value).toFixed(2)} m/s`;
  $("vy-out").textContent = `${(+$("vy").value).toFixed(2)} m/s`;
  $("wz-out").textContent = `${(+$("wz").value).toFixed(2)} rad/s`;
}
for (const id of ["push-dir", "push-force"]) $(id).addEventListener("input", showOutputs);

async function push() {
  const a = (+$("push-dir").value * Math.PI) / 180, f = +$("push-force").value;
  const body = { force_world_n: [+(f * Math.cos(a)).toFixed(3), +(f * Math.sin(a)).toFixed(3), 0],
    height_above_com_m: +$("push-height").value, duration_s: +$("push-duration").value };
  try { const r = await api("POST", "/api/v1/push", body); report("push-result", `${r.id} from tick ${r.start_tick} (t = ${r.start_time_s.toFixed(2)} s)`); }
  catch (err) { report("push-result", err.message, true); }
}
$("push").addEventListener("click", push);

let velTimer = null;
function sendVelocity() {
  showOutputs();
  clearTimeout(velTimer);
  velTimer = setTimeout(async () => {
    try { await api("PUT", "/api/v1/command/velocity", { vx: +$("vx").value, vy: +$("vy").value, wz: +$("wz").value }); report("cmd-result", "velocity sent"); }
    catch (err) { report("cmd-result", err.message, true); }
  }, 80);
}
for (const id of ["vx", "vy", "wz"]) $(id).addEventListener("input", sendVelocity);
$("stop").addEventListener("click", () => { for (const id of ["vx", "vy", "wz"]) $(id).value = 0; sendVelocity(); });
$("controller").addEventListener("change", async () => {
  try { await api("PUT", "/api/v1/controller", { name: $("controller").value }); report("cmd-result", `controller ${$("controller").value}`); }
  catch (err) { report("cmd-result", err.message, true); }
});

let lastReset = null;
async function reset(body) {
  try { const r = await api("POST", "/api/v1/reset", body); lastReset = body; report("reset-result", `running ${r.scenario} (${r.controller}, ${r.walls} walls)`); }
  catch (err) { report("reset-result", err.message, true); }
}
$("reset-scenario").addEventListener("click", () => reset({ scenario: $("scenario").value }));
$("reset-walls").addEventListener("click", () => {
  const walls = [];
  for (const side of ["left", "right"]) if ($(`wall-${side}`).checked) {
    walls.push({ side, distance_m: +$("wall-distance").value, yaw_deg: +$("wall-yaw").value, tilt_deg: +$("wall-tilt").value });
  }
  reset({ walls });
});
$("fallen-reset").addEventListener("click", () => {
  const s = brace.lastFrame?.scenario;
  reset(lastReset && (!s || s === "custom") ? lastReset : { scenario: s && s !== "custom" ? s : $("scenario").value });
});

document.addEventListener("keydown", (ev) => {
  if (ev.target.matches("input[type=number], select, textarea") || ev.ctrlKey || ev.metaKey || ev.altKey) return;
  const step = (id, d) => { const el = $(id); el.value = (+el.value + d).toFixed(2); sendVelocity(); };
  switch (ev.key.toLowerCase()) {
    case "p": push(); break;
    case "w": step("vx", 0.05); break;
    case "s": step("vx", -0.05); break;
    case "a": step("vy", 0.05); break;
    case "d": step("vy", -0.05); break;
    case "q": step("wz", 0.1); break;
    case "e": step("wz", -0.1); break;
    case " ": for (const id of ["vx", "vy", "wz"]) $(id).value = 0; sendVelocity(); ev.preventDefault(); break;
    default: return;
  }
});

// ------------------------------------------------------------------ health and scenario list
async function health() {
  try {
    const h = await api("GET", "/api/v1/health");
    $("health").innerHTML = Object.entries(h.services)
      .map(([name, s]) => `<span class="${s.alive ? "alive" : "dead"}">${name}</span>`).join("")
      + ` <span>misses ${h.deadline_misses ?? "–"}</span>`;
    if (h.viser_url) { $("viewer-link").href = h.viser_url; $("viewer-link").hidden = false; }
    $("error").hidden = true;
  } catch (err) { $("error").textContent = `gateway unreachable: ${err.message}`; $("error").hidden = false; }
}
setInterval(health, 2000); health();
api("GET", "/api/v1/openapi.json").then((doc) => {
  const names = doc.components.schemas.ResetRequest.properties.scenario.enum || [];
  $("scenario").innerHTML = names.map((n) => `<option ${n === "walk" ? "selected" : ""}>${n}</option>`).join("");
}).catch(() => {});
showOutputs();
