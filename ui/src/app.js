// The live view of driftless: the fleet table and one vehicle's track, uncertainty and
// health, from the server's own API (server-sent events read through fetch, so that the
// page sends the same bearer token as any other client; nothing is polled).
import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import "./app.css";

const $ = (sel) => document.querySelector(sel);
const TOKEN_KEY = "driftless.token";
const MAX_ROWS = 250;

// ---------------------------------------------------------------- credentials

class AuthNeeded extends Error {}

function headers() {
  const t = sessionStorage.getItem(TOKEN_KEY);
  return t ? { Authorization: `Bearer ${t}` } : {};
}

function askToken(message) {
  $("#login").hidden = false;
  $("#fleet").hidden = true;
  $("#vehicle").hidden = true;
  $("#login-error").textContent = message || "";
  status("credentials needed", "warn");
}

$("#login").addEventListener("submit", (e) => {
  e.preventDefault();
  const t = $("#token").value.trim();
  if (t) sessionStorage.setItem(TOKEN_KEY, t);
  $("#token").value = "";
  $("#login").hidden = true;
  route();
});

function status(text, kind) {
  const s = $("#status");
  s.textContent = text;
  s.className = `status ${kind || ""}`;
}

// ---------------------------------------------------------------- server-sent events

// Reads `url` as server-sent events until `signal` aborts it, calling `on(event, data)`
// with each event's parsed JSON. Resolves when the server ends the stream.
async function events(url, on, signal) {
  const res = await fetch(url, { headers: { ...headers(), Accept: "text/event-stream" }, signal });
  if (res.status === 401) throw new AuthNeeded("the token was refused");
  if (!res.ok) {
    let reason = `${res.status}`;
    try {
      reason = (await res.json()).error.reason;
    } catch (_) { /* not JSON */ }
    const err = new Error(reason);
    err.status = res.status;
    throw err;
  }
  const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buf += value;
    let cut;
    while ((cut = buf.indexOf("\n\n")) >= 0) {
      const block = buf.slice(0, cut);
      buf = buf.slice(cut + 2);
      let name = "message";
      const data = [];
      for (const line of block.split("\n")) {
        if (line.startsWith("event:")) name = line.slice(6).trim();
        else if (line.startsWith("data:")) data.push(line.slice(5).replace(/^ /, ""));
      }
      if (data.length) on(name, JSON.parse(data.join("\n")));
    }
  }
}

// Keeps a stream open: reconnects after an error or an end (a drained replica, an
// expired token) with a growing pause, until `signal` aborts.
async function follow(url, on, signal, onEnd) {
  let pause = 500;
  while (!signal.aborted) {
    try {
      await events(url, (name, data) => {
        pause = 500;
        if (name === "end") onEnd?.(data.reason);
        else on(name, data);
      }, signal);
    } catch (e) {
      if (signal.aborted) return;
      if (e instanceof AuthNeeded) {
        const had = !!headers().Authorization;
        sessionStorage.removeItem(TOKEN_KEY);
        askToken(had ? e.message : "");
        return;
      }
      if (e.status === 404 || e.status === 403) {
        onEnd?.(e.message, true);
        return;
      }
      status(`reconnecting: ${e.message}`, "warn");
    }
    await new Promise((r) => setTimeout(r, pause));
    pause = Math.min(pause * 2, 8000);
  }
}

// ---------------------------------------------------------------- formatting

const esc = (s) => String(s).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
const num = (v, d) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

// ---------------------------------------------------------------- fleet table

const fleet = { rows: [], key: "vehicle_id", dir: 1 };

const COLUMNS = [
  ["vehicle_id", (r) => `<a href="#/vehicle/${encodeURIComponent(r.session_id)}">${esc(r.vehicle_id)}</a>`],
  ["source_in_use", (r) => esc(r.source_in_use ?? r.source)],
  ["monitor", (r) => (r.monitor ? `<span class="badge ${esc(r.monitor)}">${esc(r.monitor)}</span>` : "–")],
  ["since_gnss", (r) => num(r.since_gnss, 1)],
  ["dead_reckoning", (r) => (r.dead_reckoning === undefined ? "–" : r.dead_reckoning ? '<span class="badge dr">yes</span>' : "no")],
  ["sigma_h", (r) => num(r.sigma_h, 2)],
  ["protection_level", (r) => (r.protection_level === undefined || r.protection_level === null ? "–"
    : `<span class="${r.alert ? "alert" : ""}">${num(r.protection_level, 2)}</span>`)],
  ["health", (r) => esc(health(r))],
  ["samples_per_s", (r) => num(r.samples_per_s, 0)],
];

/** A row's health; before its first pose, whether the session aligns (a car that moved
 * before its first fix) or waits. */
function health(r) {
  return r.health ?? (r.aligning_since === undefined ? "waiting" : "aligning");
}

function compare(a, b) {
  const x = a[fleet.key];
  const y = b[fleet.key];
  if (x === y) return a.vehicle_id < b.vehicle_id ? -1 : 1;
  if (x === undefined || x === null) return 1;
  if (y === undefined || y === null) return -1;
  return (x < y ? -1 : 1) * fleet.dir;
}

function renderFleet() {
  const text = $("#filter").value.trim().toLowerCase();
  const dr = $("#only-dr").checked;
  const alert = $("#only-alert").checked;
  const shown = fleet.rows.filter((r) => (!dr || r.dead_reckoning) && (!alert || r.alert) && (!text
    || [r.vehicle_id, r.source, r.source_in_use, r.monitor, health(r)].some((v) => v && String(v).toLowerCase().includes(text))));
  shown.sort(compare);
  const body = shown.slice(0, MAX_ROWS).map((r) =>
    `<tr data-session="${esc(r.session_id)}" data-vehicle="${esc(r.vehicle_id)}"${r.alert ? ' class="alerted"' : ""}>`
    + COLUMNS.map(([k, f]) => `<td data-col="${k}">${f(r)}</td>`).join("") + "</tr>").join("");
  $("#table tbody").innerHTML = body;
  $("#count").textContent = `${shown.length} of ${fleet.rows.length} vehicles`;
  $("#more").textContent = shown.length > MAX_ROWS ? `showing the first ${MAX_ROWS}: filter or sort to see the others` : "";
  for (const th of document.querySelectorAll("#table th")) {
    th.classList.toggle("sorted", th.dataset.key === fleet.key);
    th.dataset.dir = fleet.dir > 0 ? "asc" : "desc";
  }
}

for (const th of document.querySelectorAll("#table th")) {
  th.addEventListener("click", () => {
    fleet.dir = fleet.key === th.dataset.key ? -fleet.dir : 1;
    fleet.key = th.dataset.key;
    renderFleet();
  });
}
for (const el of ["#filter", "#only-dr", "#only-alert"]) $(el).addEventListener("input", renderFleet);
$("#table tbody").addEventListener("click", (e) => {
  const tr = e.target.closest("tr");
  if (tr && !e.target.closest("a")) location.hash = `#/vehicle/${encodeURIComponent(tr.dataset.session)}`;
});

/** The `fleet` event's columns as rows: a field a row has none of (null) is left out,
 * as `/v1/fleet` leaves it out. */
function rowsOf(data) {
  const columns = Object.entries(data.columns);
  return Array.from({ length: data.n }, (_, i) => {
    const r = {};
    for (const [k, v] of columns) if (v[i] !== null) r[k] = v[i];
    return r;
  });
}

function showFleet(signal) {
  $("#fleet").hidden = false;
  status("connecting…");
  follow("../v1/fleet/events", (_, data) => {
    fleet.rows = rowsOf(data);
    renderFleet();
    status(`live · ${new Date().toLocaleTimeString()}`, "ok");
  }, signal, (reason) => status(`reconnecting: ${reason}`, "warn"));
}

// ---------------------------------------------------------------- vehicle view

let view = null;

function series(label, stroke, extra) {
  return { label, stroke, width: 1.5, points: { show: false }, ...extra };
}

// Shades the dead-reckoning spans of the time axis.
function shade(u) {
  if (!view || !view.points.length) return;
  const { ctx, bbox } = u;
  ctx.save();
  ctx.fillStyle = "rgba(240, 150, 40, 0.16)";
  let start = null;
  const pts = view.points;
  for (let i = 0; i <= pts.length; i++) {
    const p = pts[i];
    if (p && p.dead_reckoning && start === null) start = p.t;
    if ((!p || !p.dead_reckoning) && start !== null) {
      const x0 = u.valToPos(start, "x", true);
      const x1 = u.valToPos(p ? p.t : pts[pts.length - 1].t, "x", true);
      ctx.fillRect(x0, bbox.top, Math.max(x1 - x0, 1), bbox.height);
      start = null;
    }
  }
  ctx.restore();
}

function plot(target, title, yLabel, lines) {
  const width = Math.max(target.clientWidth, 320);
  return new uPlot({
    title,
    width,
    height: 190,
    scales: { x: { time: false } },
    legend: { live: false },
    series: [{ label: "t (s)" }, ...lines],
    axes: [{ label: "t (s)" }, { label: yLabel }],
    hooks: { drawClear: [shade] },
  }, [[], ...lines.map(() => [])], target);
}

function makeView(id) {
  for (const el of ["#plot-position", "#plot-velocity", "#plot-scale"]) $(el).innerHTML = "";
  view = {
    id,
    points: [],
    fixes: [],
    info: null,
    plots: {
      position: plot($("#plot-position"), "horizontal uncertainty", "m", [
        series("σh", "#2a6fdb"),
        series("protection level", "#7b3fbf"),
        series("alert limit", "#d33", { dash: [6, 4] }),
      ]),
      velocity: plot($("#plot-velocity"), "velocity source σ", "m/s", [
        series("aleatoric vx", "#1b9e77"),
        series("aleatoric vy", "#1b9e77", { dash: [4, 3] }),
        series("epistemic vx", "#d95f02"),
        series("epistemic vy", "#d95f02", { dash: [4, 3] }),
        series("total vx (no parts)", "#666"),
      ]),
      scale: plot($("#plot-scale"), "velocity scale state s (the source reads (1 + s) × the truth)", "%", [
        series("s", "#2a6fdb"),
        series("−1σ", "#9bb7e8", { dash: [3, 3] }),
        series("+1σ", "#9bb7e8", { dash: [3, 3] }),
      ]),
    },
  };
}

function take(data) {
  if (data.restart) {
    view.points = [];
    view.fixes = [];
  }
  view.info = data;
  view.points.push(...data.points);
  view.fixes.push(...data.fixes);
  const newest = view.points.length ? view.points[view.points.length - 1].t : 0;
  const from = newest - data.keep_s;
  while (view.points.length && view.points[0].t < from) view.points.shift();
  while (view.fixes.length && view.fixes[0].t < from) view.fixes.shift();
}

function renderNow() {
  const d = view.info;
  const g = d.glance || {};
  const last = view.points[view.points.length - 1];
  $("#v-title").textContent = `${d.vehicle_id} · ${d.source}`;
  const values = {
    source_in_use: g.source_in_use ?? "–",
    monitor: g.monitor ?? "–",
    health: health({ health: g.health, aligning_since: d.aligning_since }),
    since_gnss: num(g.since_gnss, 1),
    sigma_h: num(g.sigma_h, 2),
    protection_level: num(g.protection_level, 2),
    alert_limit_m: num(d.alert_limit_m, 2),
    scale: last ? `${num(100 * last.scale, 2)} ± ${num(100 * last.scale_std, 2)} %` : "–",
  };
  for (const [k, v] of Object.entries(values)) {
    const el = document.querySelector(`#v-now [data-field="${k}"]`);
    el.textContent = v;
    el.classList.toggle("alert", k === "protection_level" && !!g.alert);
    el.classList.toggle("dr", k === "since_gnss" && !!g.dead_reckoning);
  }
}

function renderPlots() {
  const p = view.points;
  const t = p.map((x) => x.t);
  const col = (f) => p.map((x) => { const v = f(x); return v === undefined ? null : v; });
  view.plots.position.setData([t, col((x) => x.sigma_h), col((x) => x.protection_level),
    p.map(() => view.info.alert_limit_m)]);
  view.plots.velocity.setData([t,
    col((x) => x.aleatoric?.[0]), col((x) => x.aleatoric?.[1]),
    col((x) => x.epistemic?.[0]), col((x) => x.epistemic?.[1]),
    col((x) => (x.aleatoric ? null : x.velocity_sigma?.[0]))]);
  view.plots.scale.setData([t, col((x) => 100 * x.scale), col((x) => 100 * (x.scale - x.scale_std)),
    col((x) => 100 * (x.scale + x.scale_std))]);
}

// The ENU track, north up, one metre the same on both axes.
function renderTrack() {
  const c = $("#track");
  const dpr = window.devicePixelRatio || 1;
  const w = c.clientWidth || 640;
  const h = c.clientHeight || 520;
  if (c.width !== Math.round(w * dpr)) { c.width = Math.round(w * dpr); c.height = Math.round(h * dpr); }
  const ctx = c.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const pts = view.points;
  if (!pts.length) {
    ctx.fillStyle = "#888";
    ctx.fillText("no pose yet: the filter starts at standstill with GNSS", 16, 24);
    return;
  }
  const axes = pts.map((p) => ellipse(p.cov));
  let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
  const grow = (x, y, r) => { x0 = Math.min(x0, x - r); x1 = Math.max(x1, x + r); y0 = Math.min(y0, y - r); y1 = Math.max(y1, y + r); };
  pts.forEach((p, i) => grow(p.east, p.north, Math.min(2 * axes[i].a, 200)));
  view.fixes.forEach((f) => grow(f.east, f.north, 0));
  const pad = 24;
  const span = Math.max(x1 - x0, y1 - y0, 5);
  const s = Math.min((w - 2 * pad) / Math.max(x1 - x0, 1e-3), (h - 2 * pad) / Math.max(y1 - y0, 1e-3), (Math.min(w, h) - 2 * pad) / 5);
  const cx = (x0 + x1) / 2;
  const cy = (y0 + y1) / 2;
  const X = (e) => w / 2 + (e - cx) * s;
  const Y = (n) => h / 2 - (n - cy) * s;

  // the track, dead-reckoned stretches in orange
  ctx.lineWidth = 2;
  for (let i = 1; i < pts.length; i++) {
    ctx.strokeStyle = pts[i].dead_reckoning ? "#e67814" : "#2a6fdb";
    ctx.beginPath();
    ctx.moveTo(X(pts[i - 1].east), Y(pts[i - 1].north));
    ctx.lineTo(X(pts[i].east), Y(pts[i].north));
    ctx.stroke();
  }
  // GNSS fixes over it
  ctx.fillStyle = "#1b9e77";
  for (const f of view.fixes) ctx.fillRect(X(f.east) - 1.5, Y(f.north) - 1.5, 3, 3);
  // 2-sigma ellipses every few seconds (86.5 % of a 2-D Gaussian); where even the
  // largest would be a few pixels, all are drawn magnified, and the figure says by how much
  const every = Math.max(1, Math.round(4 / (view.info.every_s || 0.5)));
  const drawn = pts.map((p, i) => i).filter((i) => i % every === 0 || i === pts.length - 1);
  const largest = Math.max(...drawn.map((i) => 2 * axes[i].a * s));
  const k = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000].find((f) => f * largest >= 24) || 1000;
  ctx.lineWidth = 1.2;
  for (const i of drawn) {
    const p = pts[i];
    const { a, b, angle } = axes[i];
    ctx.strokeStyle = p.dead_reckoning ? "rgba(200, 90, 10, 0.85)" : "rgba(42, 111, 219, 0.7)";
    ctx.beginPath();
    ctx.ellipse(X(p.east), Y(p.north), Math.max(2 * a * s * k, 0.5), Math.max(2 * b * s * k, 0.5), -angle, 0, 2 * Math.PI);
    ctx.stroke();
  }
  ctx.fillStyle = "#333";
  ctx.fillText(k > 1 ? `2σ ellipses drawn ×${k}` : "2σ ellipses to scale", w - pad - 130, h - pad);
  c.dataset.magnified = String(k);
  const last = pts[pts.length - 1];
  ctx.fillStyle = "#111";
  ctx.beginPath();
  ctx.arc(X(last.east), Y(last.north), 4, 0, 2 * Math.PI);
  ctx.fill();
  // scale bar
  const bar = niceLength(span / 4);
  ctx.strokeStyle = "#333";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(pad, h - pad);
  ctx.lineTo(pad + bar * s, h - pad);
  ctx.stroke();
  ctx.fillStyle = "#333";
  ctx.fillText(`${bar} m`, pad, h - pad - 6);
  ctx.fillText("N ↑", w - pad - 16, pad);
}

function niceLength(x) {
  const p = 10 ** Math.floor(Math.log10(Math.max(x, 1e-3)));
  return [1, 2, 5, 10].map((m) => m * p).filter((v) => v <= x).pop() || p;
}

// Semi-axes (1-sigma) and angle (rad from east) of a covariance [xx, xy, yy].
function ellipse([xx, xy, yy]) {
  const mean = (xx + yy) / 2;
  const d = Math.sqrt(((xx - yy) / 2) ** 2 + xy * xy);
  return { a: Math.sqrt(Math.max(mean + d, 0)), b: Math.sqrt(Math.max(mean - d, 0)), angle: 0.5 * Math.atan2(2 * xy, xx - yy) };
}

function showVehicle(id, signal) {
  $("#vehicle").hidden = false;
  $("#v-ended").hidden = true;
  $("#v-title").textContent = "…";
  makeView(id);
  status("connecting…");
  follow(`../v1/sessions/${encodeURIComponent(id)}/trace/events`, (_, data) => {
    take(data);
    renderNow();
    renderPlots();
    renderTrack();
    status(`live · ${new Date().toLocaleTimeString()}`, "ok");
  }, signal, (reason, final) => {
    if (reason === "session closed" || final) {
      $("#v-ended").hidden = false;
      $("#v-ended").textContent = `stream ended: ${reason}`;
      status(reason, "warn");
    } else {
      status(`reconnecting: ${reason}`, "warn");
    }
  });
}

window.addEventListener("resize", () => {
  if (!view || $("#vehicle").hidden) return;
  for (const [k, u] of Object.entries(view.plots)) u.setSize({ width: Math.max($(`#plot-${k}`).clientWidth, 320), height: 190 });
  renderTrack();
});

// ---------------------------------------------------------------- routes

let current = null;

function route() {
  current?.abort();
  current = new AbortController();
  $("#fleet").hidden = true;
  $("#vehicle").hidden = true;
  const m = location.hash.match(/^#\/vehicle\/(.+)$/);
  if (m) showVehicle(decodeURIComponent(m[1]), current.signal);
  else showFleet(current.signal);
}

window.addEventListener("hashchange", route);
route();
