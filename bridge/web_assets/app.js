// swarmguard live map: reads the process's read-only endpoints (/timeline.json, /frames.json, /events) and draws
// the swarm frame (NED metres, north up) in SVG. Frames: schema swarmguard.map/1 (docs/bridge.md).
"use strict";

const EARTH_R = 6378137.0;  // the gateway's flat-earth frame about the origin
const MAX_CACHE = 600;
const $ = (id) => document.getElementById(id);
const S = {
  meta: null, seqs: [], ts: [], cache: new Map(), frame: null, index: -1,
  follow: true, playing: false, playT: null, speed: 1, entity: null,
  view: { auto: true, n0: 0, e0: 0, half: 20 }, fetching: false, cursor: null, drag: null, lastTimeline: 0,
};

function esc(s) { return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c])); }
function fmt(x, nd = 1) { return x === null || x === undefined || !isFinite(x) ? "–" : Number(x).toFixed(nd); }
function dist(x) { return !isFinite(x) ? "–" : x >= 1000 ? (x / 1000).toFixed(2) + " km" : x >= 10 ? x.toFixed(1) + " m" : x.toFixed(2) + " m"; }
function color(sysid) { return `hsl(${(sysid * 137.508) % 360}, 62%, 42%)`; }
function bisectRight(a, x) { let lo = 0, hi = a.length; while (lo < hi) { const m = (lo + hi) >> 1; if (a[m] <= x) lo = m + 1; else hi = m; } return lo; }
function median(a) { const b = a.filter((x) => isFinite(x)).sort((x, y) => x - y); if (!b.length) return NaN; const m = b.length >> 1; return b.length % 2 ? b[m] : (b[m - 1] + b[m]) / 2; }

function toGeo(n, e) {
  const o = (S.frame && S.frame.origin) || (S.meta && S.meta.origin);
  if (!o) return null;
  const lat = o.lat_deg + (n / EARTH_R) * 180 / Math.PI;
  const lon = o.lon_deg + (e / (EARTH_R * Math.cos(o.lat_deg * Math.PI / 180))) * 180 / Math.PI;
  return [lat, lon];
}

// ---- data -----------------------------------------------------------------------------------------
function remember(fr) {
  S.cache.set(fr.seq, fr);
  while (S.cache.size > MAX_CACHE) S.cache.delete(S.cache.keys().next().value);
}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(url + ": " + r.status);
  return r.json();
}

async function loadTimeline() {
  const tl = await getJSON("/timeline.json");
  S.meta = tl.meta; S.seqs = tl.seq; S.ts = tl.t_s; S.lastTimeline = Date.now();
  updateSlider();
}

async function fetchFrames(i) {
  if (S.fetching || i < 0 || i >= S.seqs.length) return;
  S.fetching = true;
  try {
    const frames = await getJSON(`/frames.json?start=${S.seqs[i]}&count=60`);
    frames.forEach(remember);
  } catch (e) { /* the next tick retries */ } finally { S.fetching = false; }
}

function show(i) {
  if (i < 0 || i >= S.seqs.length) return;
  S.index = i;
  const fr = S.cache.get(S.seqs[i]);
  if (fr) { S.frame = fr; render(); } else fetchFrames(i).then(() => { const f = S.cache.get(S.seqs[i]); if (f && S.index === i) { S.frame = f; render(); } });
  // prefetch what playback needs next
  if (S.playing && i + 20 < S.seqs.length && !S.cache.has(S.seqs[i + 20])) fetchFrames(i + 1);
  updateSlider();
}

function onFrame(fr) {
  remember(fr);
  if (!S.seqs.length || fr.seq > S.seqs[S.seqs.length - 1]) { S.seqs.push(fr.seq); S.ts.push(fr.t_s); }
  const hs = S.meta && S.meta.history_s;
  if (hs) {
    let cut = 0;
    while (cut < S.ts.length - 1 && S.ts[S.ts.length - 1] - S.ts[cut] > hs) cut++;
    if (cut) { S.seqs.splice(0, cut); S.ts.splice(0, cut); if (S.index >= 0) S.index = Math.max(0, S.index - cut); }
  }
  if (S.follow) { S.index = S.seqs.length - 1; S.frame = fr; render(); }
  updateSlider();
}

function connect() {
  const es = new EventSource("/events");
  es.addEventListener("open", () => setStatus("connected", "ok"));
  es.addEventListener("error", () => setStatus("disconnected, retrying", "bad"));
  es.addEventListener("meta", (ev) => {
    const m = JSON.parse(ev.data);
    const grew = !S.meta || m.last_seq !== S.meta.last_seq || m.done !== S.meta.done;
    S.meta = m;
    if (m.mode === "replay" && grew) scheduleTimeline();
    renderStatic();
  });
  es.addEventListener("frame", (ev) => onFrame(JSON.parse(ev.data)));
}

function scheduleTimeline() {  // a replay's timeline grows while the log is read: reload it, at most every 0.4 s
  if (S.timelineTimer) return;
  const wait = Math.max(0, 400 - (Date.now() - S.lastTimeline));
  S.timelineTimer = setTimeout(() => {
    S.timelineTimer = null;
    loadTimeline().then(() => { if (S.index < 0 && S.seqs.length) { show(0); if (!S.userPaused) play(true); } }).catch(() => {});
  }, wait);
}

function setStatus(text, cls) { const el = $("status"); el.textContent = text; el.className = "tag " + (cls || ""); }

// ---- playback ---------------------------------------------------------------------------------
function play(on) {
  S.playing = on;
  $("play").innerHTML = on ? "&#10074;&#10074;" : "&#9654;";
  $("play").classList.toggle("on", on);
  if (on) {
    if (S.index >= S.seqs.length - 1 && S.meta && S.meta.mode === "replay") S.index = 0;
    S.follow = false;
    S.playT = S.ts[Math.max(0, S.index)];
    S.wall = performance.now();
  }
}

function stepPlayback() {
  if (!S.playing || !S.seqs.length) return;
  const now = performance.now();
  S.playT += (now - S.wall) / 1000 * S.speed;
  S.wall = now;
  let i = Math.max(0, bisectRight(S.ts, S.playT) - 1);
  if (i >= S.seqs.length - 1) {
    i = S.seqs.length - 1;
    if (S.meta && S.meta.mode === "live") { S.follow = true; play(false); }
    else if (S.meta && S.meta.done) play(false);
  }
  if (i !== S.index) show(i);
}

function updateSlider() {
  const sl = $("slider");
  sl.max = Math.max(0, S.seqs.length - 1);
  if (S.index >= 0) sl.value = S.index;
  const t0 = S.ts.length ? S.ts[0] : 0, t1 = S.ts.length ? S.ts[S.ts.length - 1] : 0;
  const tc = S.index >= 0 ? S.ts[S.index] : t1;
  $("span").textContent = S.ts.length ? `${fmt(tc - t0, 1)} s of ${fmt(t1 - t0, 1)} s` + (S.follow ? " (live)" : ` (${fmt(tc - t1, 1)} s)`) : "no frames yet";
  $("live").classList.toggle("on", S.follow);
}

// ---- drawing ----------------------------------------------------------------------------------
function niceStep(span) {
  const raw = span / 6, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function fitTarget(fr) {
  const pts = [];
  (fr.vehicles || []).forEach((v) => { if (v.pos_ned_m) pts.push(v.pos_ned_m); });
  ((S.meta && S.meta.waypoints) || []).forEach((w) => pts.push(w));
  const c = fr.cycle;
  if (c && c.reference) c.entities.forEach((name, k) => { if (name.startsWith("lm") && c.reference[k]) pts.push(c.reference[k]); });
  if (!pts.length) return null;
  let n0 = Infinity, n1 = -Infinity, e0 = Infinity, e1 = -Infinity;
  pts.forEach((p) => { n0 = Math.min(n0, p[0]); n1 = Math.max(n1, p[0]); e0 = Math.min(e0, p[1]); e1 = Math.max(e1, p[1]); });
  return { n0: (n0 + n1) / 2, e0: (e0 + e1) / 2, half: Math.max(5, 0.6 * Math.max(n1 - n0, e1 - e0) + 2) };
}

function render() {
  const fr = S.frame;
  if (!fr) return;
  renderHeader(fr);
  renderEntities(fr);
  renderMap(fr);
  renderPanel(fr);
}

function renderStatic() {
  const m = S.meta;
  if (!m) return;
  $("title").textContent = m.title || "swarmguard";
  $("mode").textContent = m.mode === "replay" ? (m.done ? "replay" : "replay (loading…)") : "live";
  $("live").style.display = m.mode === "live" ? "" : "none";
  renderOrigin();
}

function renderOrigin() {
  const o = (S.frame && S.frame.origin) || (S.meta && S.meta.origin);
  $("origin").innerHTML = o ? `lat ${o.lat_deg.toFixed(7)}°, lon ${o.lon_deg.toFixed(7)}°, alt ${fmt(o.alt_amsl_m, 1)} m AMSL` +
    `<br><small>${esc(o.source || "")} · swarm frame: NED metres from here</small>` : "unknown (no valid home heard yet)";
}

function renderHeader(fr) {
  const c = fr.cycle, el = $("verdict");
  if (!c) { el.textContent = "no cycle yet"; el.className = "verdict"; }
  else if (!c.trusted) { el.textContent = "NO TRUSTWORTHY MAJORITY: " + c.verdict; el.className = "verdict bad"; }
  else if (c.verdict !== "ok") { el.textContent = "majority ok (" + c.verdict + ")"; el.className = "verdict warn"; }
  else { el.textContent = "majority ok"; el.className = "verdict ok"; }
  const t0 = S.ts.length ? S.ts[0] : fr.t_s;
  $("time").textContent = `t = ${fmt(fr.t_s - t0, 1)} s · cycle ${c ? c.tick : "–"}` + (c ? ` · fuse ${fmt(c.compute_ms, 1)} ms` : "");
  renderOrigin();
}

function renderEntities(fr) {
  const c = fr.cycle, sel = $("entity");
  const names = c ? c.entities : [];
  const have = Array.from(sel.options).map((o) => o.value).join(",");
  if (have !== names.join(",")) {
    sel.innerHTML = names.map((n) => `<option value="${esc(n)}">${esc(n)}</option>`).join("");
    if (S.entity && names.includes(S.entity)) sel.value = S.entity;
  }
  if (!S.entity || !names.includes(S.entity)) S.entity = names.length ? names[0] : null;
  if (S.entity) sel.value = S.entity;
}

function renderMap(fr) {
  const svg = $("map"), W = svg.clientWidth || 800, H = svg.clientHeight || 600;
  const V = S.view;
  if (V.auto) {
    const t = fitTarget(fr);
    if (t && (Math.abs(t.n0 - V.n0) + t.half > V.half || Math.abs(t.e0 - V.e0) + t.half > V.half || t.half < 0.5 * V.half)) Object.assign(V, t, { auto: true });
  }
  const k = Math.min(W, H) / (2 * V.half);
  const X = (e) => W / 2 + (e - V.e0) * k, Y = (n) => H / 2 - (n - V.n0) * k;
  S.proj = { W, H, k };
  const out = [];
  // grid and labels
  const step = niceStep(2 * V.half * Math.max(W, H) / Math.min(W, H));
  const eMin = V.e0 - W / 2 / k, eMax = V.e0 + W / 2 / k, nMin = V.n0 - H / 2 / k, nMax = V.n0 + H / 2 / k;
  out.push('<g class="grid">');
  for (let e = Math.ceil(eMin / step) * step; e <= eMax; e += step) out.push(`<line x1="${X(e)}" y1="0" x2="${X(e)}" y2="${H}"/><text x="${X(e) + 2}" y="${H - 4}">E ${+e.toFixed(3)}</text>`);
  for (let n = Math.ceil(nMin / step) * step; n <= nMax; n += step) out.push(`<line x1="0" y1="${Y(n)}" x2="${W}" y2="${Y(n)}"/><text x="${W - 70}" y="${Y(n) - 2}">N ${+n.toFixed(3)}</text>`);
  out.push("</g>");
  // scale bar
  const sx = W - 30 - step * k;
  out.push(`<g class="scale" id="scalebar" data-metres="${step}"><line x1="${sx}" y1="${H - 24}" x2="${W - 30}" y2="${H - 24}"/>` +
    `<line x1="${sx}" y1="${H - 29}" x2="${sx}" y2="${H - 19}"/><line x1="${W - 30}" y1="${H - 29}" x2="${W - 30}" y2="${H - 19}"/>` +
    `<text x="${sx}" y="${H - 32}">${step >= 1000 ? step / 1000 + " km" : step + " m"}</text></g>`);
  // north arrow
  out.push(`<g class="north"><path d="M ${W - 24} 60 l 6 16 l -6 -4 l -6 4 z" fill="#334"/><text x="${W - 28}" y="56">N</text></g>`);
  // waypoints
  ((S.meta && S.meta.waypoints) || []).forEach((w, i) => out.push(`<rect class="waypoint" data-index="${i}" x="${X(w[1]) - 7}" y="${Y(w[0]) - 7}" width="14" height="14"/>`));
  const c = fr.cycle;
  // landmarks (fused reference)
  if (c && c.reference) c.entities.forEach((name, j) => {
    const p = c.reference[j];
    if (!name.startsWith("lm") || !p) return;
    const x = X(p[1]), y = Y(p[0]);
    out.push(`<g class="landmark" data-id="${esc(name)}"><path d="M ${x - 6} ${y - 6} L ${x + 6} ${y + 6} M ${x - 6} ${y + 6} L ${x + 6} ${y - 6}"/><text x="${x + 8}" y="${y + 12}">${esc(name)}</text></g>`);
  });
  // the selected entity: every reporter's claim, each receiver's fused estimates
  const j = c && S.entity ? c.entities.indexOf(S.entity) : -1;
  const off = [], top = [];  // top: drawn over the vehicles
  const inView = (x, y) => x >= 0 && x <= W && y >= 0 && y <= H;
  if (j >= 0) {
    const ref = c.reference && c.reference[j];
    if (ref) out.push(`<circle class="reference" cx="${X(ref[1])}" cy="${Y(ref[0])}" r="11"/>`);
    const far = { mean: [], fused: [] };
    c.sysids.forEach((s, r) => {
      const b = c.baseline && c.baseline[r] && c.baseline[r][j];
      if (b) { const x = X(b[1]), y = Y(b[0]); if (inView(x, y)) top.push(`<path class="mean" data-receiver="${s}" d="M ${x - 4} ${y - 4} L ${x + 4} ${y + 4} M ${x - 4} ${y + 4} L ${x + 4} ${y - 4}"/>`); else far.mean.push({ x, y, p: b }); }
      const f = c.fused && c.fused[r] && c.fused[r][j];
      if (f) { const x = X(f[1]), y = Y(f[0]); if (inView(x, y)) top.push(`<path class="fused" data-receiver="${s}" d="M ${x} ${y - 4} L ${x + 4} ${y} L ${x} ${y + 4} L ${x - 4} ${y} z"/>`); else far.fused.push({ x, y, p: f }); }
    });
    for (const [cls, items] of Object.entries(far)) {  // one marker per kind: where the receivers' estimates went
      if (!items.length) continue;
      const x = items.reduce((a, o) => a + o.x, 0) / items.length, y = items.reduce((a, o) => a + o.y, 0) / items.length;
      const d = ref ? median(items.map((o) => Math.hypot(o.p[0] - ref[0], o.p[1] - ref[1]))) : NaN;
      off.push({ x, y, label: `${cls === "mean" ? "plain mean" : "defense"} of ${items.length}: ${dist(d)}`, cls });
    }
    c.sysids.forEach((s, r) => {
      const p = c.claims && c.claims[r] && c.claims[r][j];
      if (!p) return;
      const x = X(p[1]), y = Y(p[0]);
      const d = ref ? Math.hypot(p[0] - ref[0], p[1] - ref[1]) : NaN;
      const liar = c.suspects[r] ? " liar" : "";
      if (inView(x, y)) top.push(`<circle class="claim${liar}" data-reporter="${s}" data-n="${p[0]}" data-e="${p[1]}" cx="${x}" cy="${y}" r="3.5" fill="${color(s)}"><title>claim of ${s}: ${dist(d)} from the median</title></circle>`);
      else off.push({ x, y, label: `${s}: ${dist(d)}`, cls: "claim" + liar, reporter: s });
    });
  }
  // vehicles: own telemetry position and heading
  (fr.vehicles || []).forEach((v) => {
    if (!v.pos_ned_m) return;
    const x = X(v.pos_ned_m[1]), y = Y(v.pos_ned_m[0]);
    const hd = v.heading_deg !== null && v.heading_deg !== undefined ? v.heading_deg : v.course_deg;
    const sus = v.suspect ? " suspect" : "";
    const selected = S.entity === "veh" + v.sysid;
    let g = `<g class="vehicle${sus}" data-sysid="${v.sysid}" data-n="${v.pos_ned_m[0]}" data-e="${v.pos_ned_m[1]}" data-suspect="${v.suspect ? 1 : 0}">`;
    if (hd !== null && hd !== undefined) g += `<path d="M 0 -16 L 5 -6 L -5 -6 z" fill="${color(v.sysid)}" transform="translate(${x} ${y}) rotate(${hd})"/>`;
    if (selected) g += `<circle class="selected-ring" cx="${x}" cy="${y}" r="13"/>`;
    if (v.suspect) g += `<circle class="ring" cx="${x}" cy="${y}" r="10"/>`;
    g += `<circle class="body" cx="${x}" cy="${y}" r="7" fill="${color(v.sysid)}"/>`;
    g += `<text x="${x + 10}" y="${y - 8}">${v.sysid}${v.suspect ? " ⚠ " + fmt(v.score, 0) : ""}</text></g>`;
    out.push(g);
  });
  out.push(...top);
  // what lies outside the view: an arrow at the edge pointing at it, labels stacked so they do not overlap
  const boxes = [];
  off.slice(0, 40).forEach((o) => {
    const cx = Math.min(Math.max(o.x, 12), W - 12), cy = Math.min(Math.max(o.y, 12), H - 12);
    const ang = Math.atan2(o.y - H / 2, o.x - W / 2) * 180 / Math.PI;
    const fill = o.reporter ? color(o.reporter) : o.cls === "fused" ? "#1f9d55" : "#e07b00";
    const lw = 7 * o.label.length + 6, lx = cx < W / 2 ? cx + 10 : cx - 10 - lw;
    let ly = cy < H / 2 ? cy + 18 : cy - 8;
    const dy = cy < H / 2 ? 13 : -13;
    for (let k = 0; k < 40 && boxes.some((b) => Math.abs(b.x - lx) < Math.max(b.w, lw) && Math.abs(b.y - ly) < 12); k++) ly += dy;
    boxes.push({ x: lx, y: ly, w: lw });
    out.push(`<g class="offview ${o.cls}" data-reporter="${o.reporter || ""}"><path d="M 8 0 L -4 5 L -4 -5 z" fill="${fill}" transform="translate(${cx} ${cy}) rotate(${ang})"/>` +
      `<text x="${lx}" y="${ly}" fill="${fill}">${esc(o.label)}</text></g>`);
  });
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  svg.innerHTML = out.join("");
  renderCursor();
}

function renderPanel(fr) {
  const c = fr.cycle;
  // suspects
  const sus = [];
  if (c) c.sysids.forEach((s, r) => { if (c.suspects[r]) sus.push(`<li data-sysid="${s}">sysid ${s} — score ${fmt(c.scores[r], 1)}</li>`); });
  let note = "";
  if (c && !c.trusted) note = `<li class="none">nobody named: no trustworthy majority</li>`;
  if (c && c.disputed && c.disputed.length) note += `<li class="none">telemetry disputed: ${c.disputed.join(", ")}</li>`;
  $("suspects").innerHTML = sus.join("") + note || '<li class="none">none</li>';
  // selected entity: defense vs mean
  const j = c && S.entity ? c.entities.indexOf(S.entity) : -1;
  let info = "";
  if (j >= 0) {
    const claims = c.sysids.filter((s, r) => c.claims[r] && c.claims[r][j]).length;
    info = `${claims} claims of ${c.sysids.length} reporters`;
    if (S.entity.startsWith("veh")) {
      const sid = +S.entity.slice(3), v = (fr.vehicles || []).find((u) => u.sysid === sid);
      if (v && v.pos_ned_m) {
        const d = (a) => median(c.sysids.map((s, r) => { const p = a && a[r] && a[r][j]; return p ? Math.hypot(p[0] - v.pos_ned_m[0], p[1] - v.pos_ned_m[1]) : NaN; }));
        info += `<br>fused vs its own telemetry (median over receivers): defense <b id="err-defense">${dist(d(c.fused))}</b>, plain mean <b id="err-mean">${dist(d(c.baseline))}</b>`;
      }
    }
  }
  $("entityinfo").innerHTML = info;
  // vehicles
  const rows = (fr.vehicles || []).map((v) => {
    const p = v.pos_ned_m, g = v.geo || (p ? toGeo(p[0], p[1]) : null);
    const hd = v.heading_deg !== null && v.heading_deg !== undefined ? fmt(v.heading_deg, 0) + "°" : v.course_deg !== null && v.course_deg !== undefined ? fmt(v.course_deg, 0) + "° cog" : "–";
    const cls = v.suspect ? "suspect" : v.state && v.state !== "admitted" ? "stale" : "";
    return `<tr class="${cls}" data-sysid="${v.sysid}"><td><svg width="10" height="10"><circle cx="5" cy="5" r="4.5" fill="${color(v.sysid)}"/></svg> ${v.sysid}</td><td>${v.suspect ? "suspect" : esc(v.state || "–")}</td>` +
      `<td>${fmt(v.score, 1)}</td><td>${p ? fmt(p[0], 2) + ", " + fmt(p[1], 2) : "–"}</td><td>${p ? fmt(-p[2], 1) : "–"}</td>` +
      `<td>${g ? g[0].toFixed(6) + ", " + g[1].toFixed(6) : "–"}</td><td>${hd}</td><td>${fmt(v.rate_hz, 0)}</td><td>${fmt(v.age_s, 1)}</td></tr>`;
  });
  $("vehicles").tBodies[0].innerHTML = rows.join("");
  // links
  $("links").tBodies[0].innerHTML = (fr.links || []).map((l) => {
    const drops = Object.values(l.drops || {}).reduce((a, b) => a + b, 0);
    const detail = Object.entries(l.drops || {}).map(([k, n]) => `${k}=${n}`).join(", ");
    return `<tr><td title="${esc(l.name)}">${esc(l.name)}</td><td>${l.rx_ok}</td><td title="${esc(detail)}">${drops}</td><td>${l.tx_packets}${l.tx_errors ? " (" + l.tx_errors + " errors)" : ""}</td></tr>`;
  }).join("") || '<tr><td colspan="4">–</td></tr>';
  // identity
  const id = fr.identity && fr.identity.available ? fr.identity : S.meta && S.meta.identity;
  if (id && (id.available || id.counters)) {
    const cn = id.counters || {};
    const conf = (id.conflicts || []).map((e) => `<div class="conflict">${esc(e.kind)} sysid ${e.sysid}: bound to ${esc(e.bound)}, claimed by ${esc(e.claimant)} (${e.packets} packets)</div>`).join("");
    $("identity").innerHTML = `${cn.bound || 0} bound · ${cn.conflicts || 0} conflicts (${cn.conflict_packets || 0} packets dropped) · ${cn.unbound || 0} unbound · ${cn.rebinds || 0} rebinds` + conf;
  } else $("identity").textContent = "not available";
  // counters
  const cnt = fr.counters || {};
  $("counters").textContent = Object.entries(cnt).filter(([k, n]) => n && k !== "messages").map(([k, n]) => `${k}=${n}`).join(" · ") || "–";
}

function renderCursor() {
  const cur = S.cursor, P = S.proj;
  if (!cur || !P) { $("cursor").textContent = "north up · metres in the swarm frame"; return; }
  const e = S.view.e0 + (cur.x - P.W / 2) / P.k, n = S.view.n0 - (cur.y - P.H / 2) / P.k;
  const g = toGeo(n, e);
  $("cursor").textContent = `N ${n.toFixed(2)} m, E ${e.toFixed(2)} m` + (g ? ` · ${g[0].toFixed(7)}°, ${g[1].toFixed(7)}°` : "");
}

// ---- controls ---------------------------------------------------------------------------------
function setup() {
  $("entity").addEventListener("change", (ev) => { S.entity = ev.target.value; render(); });
  $("play").addEventListener("click", () => { S.userPaused = S.playing; play(!S.playing); });
  $("speed").addEventListener("change", (ev) => { S.speed = +ev.target.value; });
  $("live").addEventListener("click", () => { play(false); S.follow = true; show(S.seqs.length - 1); });
  $("slider").addEventListener("input", (ev) => {
    const i = +ev.target.value;
    S.follow = S.meta && S.meta.mode === "live" && i >= S.seqs.length - 1;
    if (S.playing) S.playT = S.ts[i];
    show(i);
  });
  $("fit").addEventListener("click", () => { S.view.auto = true; S.view.half = 0; render(); });
  const svg = $("map");
  svg.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    const P = S.proj; if (!P) return;
    const f = ev.deltaY > 0 ? 1.25 : 0.8;
    const e = S.view.e0 + (ev.offsetX - P.W / 2) / P.k, n = S.view.n0 - (ev.offsetY - P.H / 2) / P.k;
    S.view.auto = false;
    S.view.half = Math.min(1e6, Math.max(0.5, S.view.half * f));
    S.view.e0 = e - (e - S.view.e0) * f; S.view.n0 = n - (n - S.view.n0) * f;
    render();
  }, { passive: false });
  svg.addEventListener("mousedown", (ev) => { S.drag = { x: ev.clientX, y: ev.clientY, n0: S.view.n0, e0: S.view.e0 }; });
  window.addEventListener("mouseup", () => { S.drag = null; });
  svg.addEventListener("mousemove", (ev) => {
    S.cursor = { x: ev.offsetX, y: ev.offsetY };
    if (S.drag && S.proj) {
      S.view.auto = false;
      S.view.e0 = S.drag.e0 - (ev.clientX - S.drag.x) / S.proj.k;
      S.view.n0 = S.drag.n0 + (ev.clientY - S.drag.y) / S.proj.k;
      render();
    } else renderCursor();
  });
  svg.addEventListener("mouseleave", () => { S.cursor = null; renderCursor(); });
  window.addEventListener("resize", render);
  setInterval(stepPlayback, 50);
}

async function boot() {
  setup();
  try { await loadTimeline(); } catch (e) { setStatus("cannot reach the gateway", "bad"); }
  renderStatic();
  if (S.meta && S.meta.mode === "replay") { S.follow = false; if (S.seqs.length) { show(0); play(true); } }
  else if (S.seqs.length) show(S.seqs.length - 1);
  connect();
}

document.addEventListener("DOMContentLoaded", boot);
