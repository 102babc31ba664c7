// The operator console page. One WebSocket to the console server; everything the server sends
// replaces what came before (latest wins) and is drawn on the next display refresh. The page
// acknowledges each state message on receipt and each image after decoding it, which is the
// server's credit for the next one: a busy page gets fewer, newer messages, never a queue.
import { RemoteScene } from "./scene.js";

const $ = (id) => document.getElementById(id);
const shown = new Map();  // what each element shows: the DOM is touched only on a change (a repaint costs)
function setText(id, text) {
  const k = id + ":t";
  if (shown.get(k) !== text) { shown.set(k, text); $(id).textContent = text; }
}
function setStyle(id, prop, value) {
  const k = id + ":" + prop;
  if (shown.get(k) !== value) { shown.set(k, value); $(id).style[prop] = value; }
}
function setClass(id, cls, on) {
  const k = id + ":c:" + cls;
  if (shown.get(k) !== on) { shown.set(k, on); $(id).classList.toggle(cls, on); }
}
const STATUS_EVERY_MS = 100;  // status texts (and the force in N) are refreshed at 10 Hz, the force bar at every refresh
const PLOT_EVERY_MS = 50;
const HISTORY_S = 5.0;          // force plot window [s]
const KEY_REPEAT_MS = 100;      // held keys are re-sent this often (the device stops if they stop coming)
const STATS_EVERY_MS = 1000;
const LAT_WINDOW = 120;         // frames in the latency percentiles

const mdt = window.mdt = {      // state for people debugging and for the browser tests
  connected: false, role: "none", cid: null, mode: null, config: null, state: null, lastStateAt: 0,
  paints: [], lat: { console: [], capture: [] }, stats: {}, offsetMs: 0, rttMs: null, events: [],
  local: null, result: null, view: null, imageMode: false, framesDropped: 0, framesPainted: 0, opEnded: false,
  forceLimit: 4.0, sent: 0, renderMs: [], plotMs: [],
};

let ws = null, scene = null, plot = null;
let pendingState = null, drawnVideoSeq = null, imageSeq = 0;
let forceT = [], forceF = [];
let lastForceT = -Infinity, plotDirty = false, lastPlotAt = 0, lastStatusAt = 0;
let audio = null, shownImageMode = null;
// frames drawn whose hand-over to the compositor is still to be stamped (see frame())
const presentQueue = [], presentChannel = new MessageChannel();
presentChannel.port1.onmessage = () => { const p = presentQueue.shift(); if (p) p.t_presented = serverNowMs(); };

// ---------- connection

function connect() {
  const q = new URLSearchParams(location.search);
  const tok = q.get("token");
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws${tok ? "?token=" + encodeURIComponent(tok) : ""}`;
  ws = new WebSocket(url);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { mdt.connected = true; showMessage(null); ping(); };
  ws.onclose = () => {
    mdt.connected = false; mdt.role = "none"; renderRole();
    showMessage(mdt.opEnded ? "The operator station has ended. Results are in its output." : "Disconnected from the console — reconnecting…");
    if (!mdt.opEnded) setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onJson(JSON.parse(ev.data));
    else onImage(ev.data);
  };
}

function send(obj) {
  if (ws && ws.readyState === 1) { ws.send(JSON.stringify(obj)); mdt.sent++; }
}
mdt.send = send;  // for page extensions (study.js)

function nowWallMs() { return performance.timeOrigin + performance.now(); }
function serverNowMs() { return nowWallMs() + mdt.offsetMs; }

let pingsLeft = 6;
function ping() {
  send({ type: "ping", t: nowWallMs() });
  setTimeout(ping, pingsLeft-- > 0 ? 150 : 1000);
}

const offs = [];
function onPong(m) {
  const now = nowWallMs(), rtt = now - m.t;
  offs.push({ rtt, off: m.ts - (m.t + now) / 2 });
  if (offs.length > 20) offs.shift();
  const best = offs.reduce((a, b) => (b.rtt < a.rtt ? b : a));
  mdt.offsetMs = best.off; mdt.rttMs = best.rtt;
}

// ---------- messages

function onJson(m) {
  switch (m.type) {
    case "state":
      send({ type: "ack", s: m.seq });
      m.t_page_recv = serverNowMs();
      pendingState = m;
      mdt.state = m; mdt.lastStateAt = nowWallMs();
      if (m.force) addForce(m.force);
      break;
    case "hello":
      mdt.cid = m.cid; mdt.mode = m.mode; mdt.role = m.role;
      mdt.forceLimit = m.force_limit_n || 4; $("limitinput").value = mdt.forceLimit;
      setConfig(m.config);
      forceT = []; forceF = []; lastForceT = -Infinity;
      if (m.force) addForce(m.force);
      $("events").innerHTML = ""; mdt.events = []; lastEventSeq = 0;
      (m.events || []).forEach(addEvent);
      if (m.local) setLocal(m.local);
      if (m.result) mdt.result = m.result;
      renderRole();
      break;
    case "config": setConfig(m.config); break;
    case "role": mdt.role = m.role; renderRole(m.control_free); break;
    case "event": addEvent(m); break;
    case "result": mdt.result = m.result; break;
    case "pong": onPong(m); break;
    case "local": setLocal(m.local); break;
    case "view": showView(m.view); break;
    case "op_ended":
      mdt.opEnded = mdt.mode === "op" && !mdt.study;
      if (mdt.opEnded) showMessage("The operator station has ended.");
      break;
  }
  if (m.type === "hello") mdt.study = !!m.study;
  if (window.mdtExtension) window.mdtExtension(m);  // page extensions (study.js) see every message
}

function onImage(buf) {
  const n = new DataView(buf).getUint32(0, true);
  const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const blob = new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" });
  const tRecv = serverNowMs();
  const my = ++imageSeq;
  createImageBitmap(blob, { colorSpaceConversion: "none", premultiplyAlpha: "none" }).then((bmp) => {
    send({ type: "ack", img: head.id });
    if (my !== imageSeq) { bmp.close(); mdt.framesDropped++; return; }  // a newer frame is on its way
    head.t_page_recv = tRecv;
    head.t_decoded = serverNowMs();
    // drawn at once: the browser shows it with its next frame (waiting for requestAnimationFrame
    // would add up to one refresh)
    drawImage(bmp, head);
    bmp.close();
    mdt.imageMode = true; mdt.lastImageAt = nowWallMs();
    recordPaint("image", head.id, serverNowMs(), head.t_capture_wall * 1e3, head.t_op_recv_wall * 1e3, head.frame,
      { t_send: head.t_send_wall * 1e3, t_page_recv: head.t_page_recv, t_decoded: head.t_decoded });
  }).catch(() => send({ type: "ack", img: head.id }));
}

const METHOD_LABEL = { mmt: "MMT", mdt: "MDT", "mdt-dt": "MDT-DT" };

function setConfig(cfg) {
  mdt.config = cfg;
  mdt.state = null;  // a new OP: what the last one said no longer holds
  pendingState = null;
  if (!cfg) { setText("trialstate", "starting the next trial…"); return; }
  if (scene) scene.setWorld(cfg.world, cfg.start_m);
  drawnVideoSeq = null;
  const mb = $("method");
  const label = METHOD_LABEL[cfg.method] || cfg.method;
  mb.textContent = cfg.method !== "mmt" ? `${label} · ${(cfg.limit_m * 100).toFixed(0)} cm` : label;
  mb.className = "badge " + cfg.method;
  $("sigmalimit").innerHTML = cfg.method !== "mmt" ? `x<sub>limit</sub> ${(cfg.limit_m * 100).toFixed(1)} cm` : "MMT: no shift";
  $("hint").hidden = cfg.device !== "pointer";
  $("video").style.cursor = cfg.device === "pointer" ? "" : "default";
}

let lastEventSeq = 0;
function addEvent(ev) {
  if (ev.seq !== undefined) {
    if (ev.seq <= lastEventSeq) return;  // shown already (a reconnect's list overlaps the live ones)
    lastEventSeq = ev.seq;
  }
  const li = document.createElement("li");
  li.textContent = ev.text;
  if (/stop|stale|error|fault|refused|lost/.test(ev.kind || "")) li.className = "bad";
  else if (ev.kind === "trial") li.className = "trial";
  const ol = $("events");
  ol.insertBefore(li, ol.firstChild);
  while (ol.children.length > 30) ol.removeChild(ol.lastChild);
  mdt.events.push(ev);
  if (mdt.events.length > 100) mdt.events.shift();
}

function addForce([ts, fs]) {
  for (let i = 0; i < ts.length; i++) {
    if (ts[i] === null) continue;
    if (ts[i] < lastForceT - 0.5) { forceT = []; forceF = []; }  // a new OP process: its clock starts again
    lastForceT = ts[i];
    forceT.push(ts[i]); forceF.push(fs[i]);
    plotDirty = true;
  }
  const t0 = lastForceT - HISTORY_S - 0.2;
  let k = 0;
  while (k < forceT.length && forceT[k] < t0) k++;
  if (k) { forceT.splice(0, k); forceF.splice(0, k); }
}

// ---------- drawing

function fmt(v, d = 2) { return v === null || v === undefined || !isFinite(v) ? "—" : v.toFixed(d); }

function quantile(a, q) {
  if (!a.length) return null;
  const s = [...a].sort((x, y) => x - y);
  return s[Math.min(s.length - 1, Math.floor(q * (s.length - 1) + 0.5))];
}

function pushLat(kind, v) {
  const a = mdt.lat[kind];
  a.push(v); if (a.length > LAT_WINDOW) a.shift();
}

function frame() {
  requestAnimationFrame(frame);
  const tPaint = serverNowMs();
  const st = pendingState;
  if (st) {
    pendingState = null;
    renderState(st);
  }
  const s = mdt.state;
  // image frames (a camera at the TOP) replace the drawn scene while they come (drawn in onImage)
  if (mdt.imageMode && nowWallMs() - mdt.lastImageAt > 1500) mdt.imageMode = false;
  if (shownImageMode !== mdt.imageMode) {  // toggled on a change only (an attribute write per frame restyles)
    shownImageMode = mdt.imageMode;
    $("image").hidden = !mdt.imageMode;
    $("scene").hidden = mdt.imageMode;
  }
  if (s && s.video && s.video.seq !== drawnVideoSeq && scene) {
    drawnVideoSeq = s.video.seq;
    scene.update(s.video);
    if (!mdt.imageMode && s.video.seq > 0 && s.video.t_op_recv_wall) {
      recordPaint("state", s.video.seq, tPaint, s.video.t_capture_wall ? s.video.t_capture_wall * 1e3 : null,
        s.video.t_op_recv_wall * 1e3, null,
        { t_feed: s.t_feed_wall ? s.t_feed_wall * 1e3 : null, t_send: s.t_send_wall * 1e3, t_page_recv: s.t_page_recv });
    }
  }
  let drewScene = false;
  if (scene && !mdt.imageMode) {
    const ms = scene.render();
    drewScene = ms > 0;
    const last = mdt.paints[mdt.paints.length - 1];
    if (last && last.t_paint === tPaint) {
      last.t_drawn = serverNowMs();  // the draw calls are issued
      // a task posted now runs after this frame's rendering steps (style, layout, paint, commit and, with
      // a software compositor, the WebGL read-back): when it runs the frame has gone to the compositor
      presentQueue.push(last);
      presentChannel.port2.postMessage(0);
    }
    mdt.sceneContact = scene.contact;
    if (ms) { mdt.renderMs.push(ms); if (mdt.renderMs.length > 120) mdt.renderMs.shift(); }
  }
  const tNow = performance.now();
  // the plot is drawn in a refresh without a new video frame (30 fps video leaves every other one
  // free at 60 Hz), so that its draw and canvas hand-over do not delay the frame; overdue after 2 periods
  const plotDue = tNow - lastPlotAt >= (drewScene ? 2 * PLOT_EVERY_MS : PLOT_EVERY_MS);
  if (plotDirty && plotDue) {
    drawPlot(); plotDirty = false; lastPlotAt = tNow;
    mdt.plotMs.push(performance.now() - tNow); if (mdt.plotMs.length > 120) mdt.plotMs.shift();
  }
  adaptResolution(tNow);
  sound(s);
}

function recordPaint(kind, id, tPaint, tCap, tRecv, frameNo, extra) {
  mdt.framesPainted++;
  const p = Object.assign({ kind, id, frame: frameNo, t_paint: tPaint, t_capture: tCap, t_op_recv: tRecv }, extra || {});
  mdt.paints.push(p); if (mdt.paints.length > 600) mdt.paints.shift();
  pushLat("console", tPaint - tRecv);
  if (tCap) pushLat("capture", tPaint - tCap);
}

function drawImage(bmp, head) {
  const c = $("image");
  const w = c.clientWidth, h = c.clientHeight;
  if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
  const ctx = c.getContext("2d", { alpha: false });
  const sc = Math.min(w / bmp.width, h / bmp.height);
  const dw = Math.floor(bmp.width * sc), dh = Math.floor(bmp.height * sc);
  ctx.fillStyle = "#0b0d10"; ctx.fillRect(0, 0, w, h);
  ctx.imageSmoothingEnabled = false;
  const x0 = Math.floor((w - dw) / 2), y0 = Math.floor((h - dh) / 2);
  ctx.drawImage(bmp, x0, y0, dw, dh);
  mdt.imageRect = { x: x0, y: y0, w: dw, h: dh, scale: sc, width: bmp.width, height: bmp.height };
  $("videolabel").textContent = `remote camera · ${head.width}×${head.height} · delayed`;
}

function renderState(s) {
  const lim = mdt.forceLimit;
  const fmax = (mdt.config && mdt.config.f_max_n) || 10;
  const fn = s.fn || 0;
  const over = fn > lim;
  setStyle("forcefill", "transform", `scaleY(${Math.min(1, fn / fmax).toFixed(3)})`);
  setStyle("forcelimit", "bottom", `${Math.min(100, (100 * lim) / fmax).toFixed(1)}%`);
  setClass("forcebar", "over", over);
  setClass("forcepanel", "over", over);
  $("forcebar").dataset.force = fn.toFixed(3);
  const now = performance.now();
  if (now - lastStatusAt < STATUS_EVERY_MS) return;
  lastStatusAt = now;
  setText("forcenum", fmt(fn));  // a number changing at every refresh cannot be read (and costs a layout each time)
  setText("forcelimittext", `${lim} N`);
  setText("forcepeak", fmt(peakRecent()));
  setText("delay", s.delay ? `${(s.delay * 1e3).toFixed(0)} ms` : "—");
  setText("stiff", s.k ? `${(s.k / 100).toFixed(1)} N/cm ${s.cell_measured ? "measured" : "prior"}` : "—");
  const lm = mdt.config ? mdt.config.limit_m : 0;
  setText("sigma", `${fmt((s.sigma || 0) * 100, 1)} cm`);
  setStyle("sigmafill", "width", lm > 0 ? `${Math.min(100, (100 * (s.sigma || 0)) / lm).toFixed(1)}%` : "0%");
  setText("link", s.stale ? "stale" : s.link);
  chip("chip-link", s.link === "established" && !s.stale ? "ok" : s.link === "connecting" ? "warn" : "bad");
  setText("topstate", s.top);
  chip("chip-top", s.top === "running" ? "ok" : s.top === "hold" ? "warn" : s.top === "unknown" ? "" : "bad");
  const dis = !(s.top === "safe stop" && mdt.role === "controller" && !s.arm_pending && s.phase !== "arming");
  if ($("rearm").disabled !== dis) $("rearm").disabled = dis;
  const l = s.loop || {};
  setText("loop", `${l.rate_hz ? l.rate_hz.toFixed(0) : "—"} Hz · ${l.missed || 0} missed`);
  const v = s.video || {};
  const fps = mdt.imageMode ? s.image_fps : v.fps;
  const cap = quantile(mdt.lat.capture, 0.5), con = quantile(mdt.lat.console, 0.5);
  setText("videostat", `${fmt(fps, 0)} fps · ${cap === null ? "—" : cap.toFixed(0) + " ms"}`);
  $("videostat").title = `capture to display ${cap === null ? "—" : cap.toFixed(0)} ms (p50), of which the console ${con === null ? "—" : con.toFixed(0)} ms`;
  const phase = s.phase === "running" ? `trial ${fmt(s.t_trial, 1)} s` : s.phase;
  setText("trialstate", phase + (v.contact ? " · contact on video" : ""));
  setClass("trialstate", "running", s.phase === "running");
}

// A canvas drawn without a GPU costs per pixel: when refreshes come late, draw the scene at
// a lower resolution (the browser scales it up) rather than showing frames late.
const RES_STEPS = [1, 0.75, 0.5];
let resStep = 0, frameTimes = [], lastFrameAt = 0, lastResChange = 0;
function adaptResolution(t) {
  if (lastFrameAt) { frameTimes.push(t - lastFrameAt); if (frameTimes.length > 30) frameTimes.shift(); }
  lastFrameAt = t;
  if (!scene || frameTimes.length < 30 || t - lastResChange < 2000) return;
  const med = quantile(frameTimes, 0.5);
  if (med > 24 && resStep < RES_STEPS.length - 1) resStep++;
  else if (med < 17.5 && resStep > 0 && t - lastResChange > 10000) resStep--;
  else return;
  lastResChange = t; frameTimes = [];
  scene.setResolution(RES_STEPS[resStep] * Math.min(window.devicePixelRatio || 1, 2));
  mdt.resolution = RES_STEPS[resStep];
}

function peakRecent() {
  let m = 0;
  for (let i = Math.max(0, forceF.length - 500); i < forceF.length; i++) if (forceF[i] > m) m = forceF[i];
  return m;
}

function chip(id, cls) {
  for (const c of ["ok", "warn", "bad"]) setClass(id, c, c === cls);
}

function makePlot() {
  const el = $("plot");
  const opts = {
    width: el.clientWidth || 600, height: 160, legend: { show: false }, cursor: { show: false },
    scales: { x: { time: false }, y: { range: (u, lo, hi) => [0, Math.max(mdt.forceLimit * 1.25, hi * 1.1, 1)] } },
    axes: [
      { stroke: "#8b95a5", grid: { stroke: "#262b33" }, ticks: { stroke: "#262b33" },
        incrs: [1, 2, 5], values: (u, vals) => vals.map((v) => (lastForceT > -Infinity ? `${Math.round(v - lastForceT) || 0} s` : "")) },
      { stroke: "#8b95a5", grid: { stroke: "#262b33" }, ticks: { stroke: "#262b33" }, size: 50, values: (u, vals) => vals.map((v) => v + " N") },
    ],
    series: [{}, { stroke: "#3fb950", width: 2, points: { show: false } },
      { stroke: () => (peakNow() > mdt.forceLimit ? "#f85149" : "#c9d1d9"), width: 1.5, dash: [6, 5], points: { show: false } }],
  };
  plot = new uPlot(opts, [[0], [0], [mdt.forceLimit]], el);
  new ResizeObserver(() => plot.setSize({ width: el.clientWidth, height: el.clientHeight || 160 })).observe(el);
}

function peakNow() {
  const n = forceF.length;
  return n ? Math.max(...forceF.slice(Math.max(0, n - 20))) : 0;
}

function drawPlot() {
  if (!plot || !forceT.length) return;
  const lim = forceT.map(() => mdt.forceLimit);
  plot.batch(() => {
    plot.setData([forceT, forceF, lim], false);
    plot.setScale("x", { min: lastForceT - HISTORY_S, max: lastForceT });
  });
}

function sound(s) {
  if (!$("sound").checked || !s) { if (audio) audio.gain.gain.value = 0; return; }
  if (!audio) {
    const ctx = new AudioContext();
    const osc = ctx.createOscillator(), gain = ctx.createGain();
    osc.type = "triangle"; osc.connect(gain); gain.connect(ctx.destination); gain.gain.value = 0; osc.start();
    audio = { ctx, osc, gain };
  }
  const f = s.fn || 0;
  audio.osc.frequency.setTargetAtTime(220 + 110 * f, audio.ctx.currentTime, 0.01);
  audio.gain.gain.setTargetAtTime(f > 0.02 ? Math.min(0.25, 0.05 + 0.03 * f) : 0, audio.ctx.currentTime, 0.01);
}

// ---------- roles

function renderRole(controlFree) {
  const r = $("role");
  if (!mdt.connected) { r.textContent = "disconnected"; r.className = "role"; }
  else if (mdt.role === "controller") { r.textContent = "● you drive"; r.className = "role controller"; }
  else { r.textContent = "viewing (another tab drives)"; r.className = "role"; }
  $("takecontrol").hidden = !(mdt.connected && mdt.role === "viewer" && controlFree);
  document.body.classList.toggle("viewer", mdt.role !== "controller");
}

// ---------- pointer and keys (pointer device)

const keys = new Set();
let drag = null, keyTimer = null, lastTarget = null;
const KEYMAP = { ArrowUp: [0, 0, 1], ArrowDown: [0, 0, -1], ArrowLeft: [-1, 0, 0], ArrowRight: [1, 0, 0],
  PageUp: [0, 1, 0], PageDown: [0, -1, 0] };

function canDrive() {
  return mdt.role === "controller" && mdt.config && mdt.config.device === "pointer" && !mdt.view;
}

function masterNow() {
  const s = mdt.state;
  if (s && s.xm && s.xm[0] !== null) return s.xm.slice();
  return mdt.config ? mdt.config.start_m.slice() : [0, 0, 0.1];
}

function sendTarget(t) {
  lastTarget = t;
  send({ type: "pointer", drag: true, keys: false, x: t[0], y: t[1], z: t[2] });
}

function setupInput() {
  const v = $("video");
  v.addEventListener("pointerdown", (e) => {
    if (!canDrive() || e.button !== 0) return;
    v.setPointerCapture(e.pointerId);
    v.classList.add("dragging");
    drag = { x: e.clientX, y: e.clientY, anchor: masterNow(), mpp: scene ? scene.metresPerPixel() : 0.0005 };
    e.preventDefault();
  });
  v.addEventListener("pointermove", (e) => {
    if (!drag || !canDrive()) return;
    const evs = e.getCoalescedEvents ? e.getCoalescedEvents() : [e];
    const last = evs.length ? evs[evs.length - 1] : e;
    const dx = (last.clientX - drag.x) * drag.mpp, dz = -(last.clientY - drag.y) * drag.mpp;
    sendTarget([drag.anchor[0] + dx, drag.anchor[1], drag.anchor[2] + dz]);
  });
  const end = (e) => {
    if (!drag) return;
    drag = null;
    v.classList.remove("dragging");
    try { v.releasePointerCapture(e.pointerId); } catch (err) { /* already released */ }
  };
  v.addEventListener("pointerup", end);
  v.addEventListener("pointercancel", end);
  v.addEventListener("wheel", (e) => {
    if (!canDrive()) return;
    e.preventDefault();
    const t = drag ? (lastTarget || masterNow()) : masterNow();
    const dy = -Math.sign(e.deltaY) * 0.002;  // 2 mm per wheel step, away from / toward the camera
    if (drag) drag.anchor[1] += dy;
    sendTarget([t[0], t[1] + dy, t[2]]);
  }, { passive: false });
  window.addEventListener("keydown", (e) => {
    if (!(e.key in KEYMAP) || e.target.tagName === "SELECT" || e.target.tagName === "INPUT") return;
    e.preventDefault();  // the page never scrolls: arrow keys are the master's
    // a key is held whether or not the page may drive now: a key pressed between two trials (no
    // OP config yet) or before control was taken moves the handle once driving is possible,
    // instead of being lost until it is pressed again
    if (!keys.has(e.key)) { keys.add(e.key); sendKeys(); }
  });
  window.addEventListener("keyup", (e) => {
    if (keys.delete(e.key)) sendKeys();
  });
  window.addEventListener("blur", () => { if (keys.size) { keys.clear(); sendKeys(); } });
  const sp = $("speed");
  for (const vms of [0.05, 0.10, 0.20, 0.35]) {
    const o = document.createElement("option");
    o.value = vms; o.textContent = `${(vms * 100).toFixed(0)} cm/s`;
    sp.appendChild(o);
  }
  sp.value = "0.1";
}

function sendKeys() {
  clearTimeout(keyTimer);
  if (keys.size) keyTimer = setTimeout(sendKeys, KEY_REPEAT_MS);  // the key state is repeated while held
  if (!canDrive()) return;
  const sp = parseFloat($("speed").value) || 0.1;
  let d = [0, 0, 0];
  for (const k of keys) d = d.map((c, i) => c + KEYMAP[k][i]);
  const n = Math.hypot(...d);
  const vel = n > 0 ? d.map((c) => (sp * c) / n) : [0, 0, 0];
  send({ type: "pointer", drag: false, keys: keys.size > 0, vx: vel[0], vy: vel[1], vz: vel[2] });
}

// ---------- local mode: settings and trials

const CHOICES = {
  "set-delay": [[0, "0 ms"], [50, "50 ms"], [100, "100 ms"], [200, "200 ms"], [400, "400 ms"], [1000, "1 s"]],
  "set-limit": [[0, "0 cm"], [2, "2 cm"], [3, "3 cm"], [5, "5 cm"], [8, "8 cm"], [12, "12 cm"]],
  "set-k": [[1, "1 N/cm"], [5, "5 N/cm"], [25, "25 N/cm"]],
  "set-prior": [[1, "1 N/cm"], [5, "5 N/cm"], [25, "25 N/cm"]],
};
const SETKEY = { "set-delay": "delay_ms", "set-limit": "limit_cm", "set-k": "stiffness_n_per_cm", "set-prior": "prior_n_per_cm" };

function setupLocal() {
  for (const [id, opts] of Object.entries(CHOICES)) {
    const sel = $(id);
    for (const [v, label] of opts) {
      const o = document.createElement("option");
      o.value = v; o.textContent = label; sel.appendChild(o);
    }
    sel.addEventListener("change", () => sendSettings({ [SETKEY[id]]: parseFloat(sel.value) }));
  }
  document.querySelectorAll("#seg-method button").forEach((b) =>
    b.addEventListener("click", () => sendSettings({ method: b.dataset.method })));
  $("newtrial").addEventListener("click", () => send({ type: "new_trial" }));
}

function sendSettings(part) {
  if (!mdt.local) return;
  send({ type: "settings", settings: Object.assign({}, mdt.local.settings, part) });
}

function setLocal(loc) {
  mdt.local = loc;
  $("trialsbox").hidden = false;
  const s = loc.settings;
  document.querySelectorAll("#seg-method button").forEach((b) => b.classList.toggle("on", b.dataset.method === s.method));
  for (const [id, key] of Object.entries(SETKEY)) {
    const sel = $(id);
    if (![...sel.options].some((o) => parseFloat(o.value) === s[key])) {
      const o = document.createElement("option");
      o.value = s[key]; o.textContent = s[key]; sel.appendChild(o);
    }
    sel.value = String(s[key]);
    sel.disabled = mdt.role !== "controller";
  }
  $("set-limit").disabled = mdt.role !== "controller" || s.method === "mmt";
  $("newtrial").disabled = mdt.role !== "controller";
  document.querySelectorAll("#seg-method button").forEach((b) => (b.disabled = mdt.role !== "controller"));
  $("localstatus").textContent = loc.status || "";
  const tb = document.querySelector("#trials tbody");
  tb.innerHTML = "";
  loc.trials.slice().reverse().forEach((t, i) => {
    const tr = document.createElement("tr");
    if (!t.completed) tr.className = "aborted";
    else if (i === 0) tr.className = "newest";
    const m = t.metrics || {};
    const cells = [t.n, METHOD_LABEL[t.method] || t.method, `${t.delay_ms} ms`, t.method !== "mmt" ? `${t.limit_cm} cm` : "—",
      `${t.stiffness_n_per_cm} N/cm`, `${t.prior_n_per_cm} N/cm`,
      m.asynchrony_s === undefined ? (t.completed ? "no touch" : t.note || "aborted") : `${(m.asynchrony_s * 1e3).toFixed(0)} ms`,
      m.model_jump_n === undefined ? "" : `${m.model_jump_n.toFixed(2)} N`,
      m.shift_at_contact_m === undefined ? "" : `${(m.shift_at_contact_m * 100).toFixed(1)} cm`,
      m.peak_master_force_n === undefined ? "" : `${m.peak_master_force_n.toFixed(1)} N`];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c; tr.appendChild(td);
    }
    tb.appendChild(tr);
  });
}

// ---------- views (instructions, questions, ratings, breaks)

function showView(view) {
  mdt.view = view;
  const el = $("view");
  if (!view) { el.hidden = true; return; }
  $("viewtitle").textContent = view.title || "";
  const body = $("viewbody");
  body.innerHTML = "";
  const answers = {};
  for (const b of view.blocks || []) {
    if (b.kind === "text") {
      const p = document.createElement("p"); p.textContent = b.text; body.appendChild(p);
    } else if (b.kind === "choice") {
      if (b.label) { const p = document.createElement("p"); p.textContent = b.label; body.appendChild(p); }
      const row = document.createElement("div"); row.className = "choice";
      for (const o of b.options) {
        const bt = document.createElement("button");
        bt.type = "button"; bt.textContent = o.label; bt.dataset.value = JSON.stringify(o.value);
        bt.addEventListener("click", () => {
          answers[b.name] = o.value;
          row.querySelectorAll("button").forEach((x) => x.classList.toggle("on", x === bt));
        });
        row.appendChild(bt);
      }
      body.appendChild(row);
    } else if (b.kind === "textarea") {
      const ta = document.createElement("textarea");
      ta.maxLength = b.max_chars || 500;
      ta.addEventListener("input", () => (answers[b.name] = ta.value));
      body.appendChild(ta);
    }
  }
  const btn = $("viewsubmit");
  btn.textContent = view.submit || "Continue";
  btn.onclick = () => send({ type: "response", view: view.id, answers });
  el.hidden = false;
}

// ---------- start

function statsLoop() {
  const q = (k, p) => quantile(mdt.lat[k], p);
  mdt.stats = { console_p50_ms: q("console", 0.5), console_p95_ms: q("console", 0.95), capture_p50_ms: q("capture", 0.5),
    capture_p95_ms: q("capture", 0.95), frames_painted: mdt.framesPainted, frames_dropped: mdt.framesDropped,
    render_p50_ms: quantile(mdt.renderMs, 0.5) };
  const out = { type: "stats" };
  for (const [k, v] of Object.entries(mdt.stats)) if (v !== null && isFinite(v)) out[k] = v;
  send(out);
  setTimeout(statsLoop, STATS_EVERY_MS);
}

window.addEventListener("DOMContentLoaded", () => {
  try { scene = new RemoteScene($("scene")); } catch (e) { showMessage("This browser cannot draw the scene (no 2D canvas)"); }
  makePlot();
  setupInput();
  setupLocal();
  $("rearm").addEventListener("click", () => send({ type: "arm" }));
  $("takecontrol").addEventListener("click", () => send({ type: "take_control" }));
  $("limitinput").addEventListener("change", (e) => {
    const v = parseFloat(e.target.value);
    if (isFinite(v) && v > 0) mdt.forceLimit = v;
  });
  connect();
  requestAnimationFrame(frame);
  setTimeout(statsLoop, STATS_EVERY_MS);
});

function showMessage(text) {
  const m = $("message");
  m.hidden = !text;
  if (text) m.textContent = text;
}
