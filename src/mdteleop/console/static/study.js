// The participant's page of a user study (mdteleop study a|b): round panel, reference ball (A),
// errors as they happen (B: force > 4 N, time > 15 s), a wait screen between rounds.
// Reads window.mdt (console.js) and the server's {"type": "study"} messages; sends only "end_trial".
const $ = (id) => document.getElementById(id);
const study = window.mdtStudy = { round: null, t0: null, forceErrors: 0, overForce: false, speeds: [] };
const TRACK_M = 0.10; // [m] the reference ball's travel: the paper's 10 cm start height

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

function build() {
  const video = $("video");
  const box = el("div", { id: "studybox", hidden: "" });
  video.appendChild(box);
  const wait = el("div", { id: "studywait", hidden: "" }, "Please wait: the next round is being prepared…");
  video.appendChild(wait);
}

function showRound(m) {
  study.round = m; study.t0 = null; study.forceErrors = 0; study.overForce = false; study.speeds = [];
  window.mdt.state = null;  // the last round's station said nothing about this one
  $("studywait").hidden = true;
  const box = $("studybox");
  box.innerHTML = "";
  const title = m.kind === "reference" ? "Reference round (no delay)" : m.kind === "training" ? "Training round" : "Round";
  box.appendChild(el("h3", {}, title));
  if (m.experiment === "a") {
    const v = m.target_velocity_m_per_s;
    const sp = $("speed");  // the arrow keys move at the target velocity (pointer device)
    for (const o of sp.options) if (Math.abs(parseFloat(o.value) - v) < 1e-6) sp.value = o.value;
    box.appendChild(el("div", {}, `Follow the orange ball: ${(v * 100).toFixed(0)} cm/s`));
    const track = el("div", { id: "studytrack" });
    track.appendChild(el("div", { id: "studyball" }));
    track.appendChild(el("div", { id: "studyfloor" }));
    box.appendChild(track);
    box.appendChild(el("div", {}, "your speed"));
    box.appendChild(el("div", { id: "studyspeed", class: "big" }, "—"));
    box.appendChild(el("div", { class: "small dim" }, "Touch the surface, press briefly, move back up."));
  } else {
    box.appendChild(el("div", {}, "Touch the left, middle and right area, one after the other."));
    box.appendChild(el("div", { id: "studytime", class: "big" }, "0.0 s"));
    box.appendChild(el("div", { id: "studyerrors", class: "ok" }, "no errors"));
    const done = el("button", { id: "studydone", type: "button" }, "I touched all three");
    done.addEventListener("click", () => window.mdt.send({ type: "end_trial" }));
    box.appendChild(done);
  }
  box.hidden = false;
}

function between() {
  study.round = null;
  $("studybox").hidden = true;
  $("studywait").hidden = !(window.mdt && !window.mdt.view);
}

function tick() {
  const r = study.round, s = window.mdt && window.mdt.state;
  if (r && s && s.started) {
    if (study.t0 === null) study.t0 = performance.now();
    const t = (performance.now() - study.t0) / 1000;
    if (r.experiment === "a") {
      const v = r.target_velocity_m_per_s, period = TRACK_M / v + 0.6;
      const ph = Math.min((t % period) / (TRACK_M / v), 1);
      const ball = $("studyball");
      if (ball) ball.style.top = `${ph * 130}px`;
      const vz = s.vm && s.vm[2];
      if (vz !== null && vz !== undefined) {
        study.speeds.push(Math.abs(vz)); if (study.speeds.length > 30) study.speeds.shift();
        const mean = study.speeds.reduce((a, b) => a + b, 0) / study.speeds.length;
        $("studyspeed").textContent = `${(mean * 100).toFixed(1)} cm/s`;
      }
    } else {
      const over = s.fn !== null && s.fn > r.force_limit_n;
      if (over && !study.overForce) study.forceErrors++;
      study.overForce = over;
      $("studytime").textContent = `${t.toFixed(1)} s`;
      const errs = [];
      if (study.forceErrors) errs.push(`force above ${r.force_limit_n} N (${study.forceErrors}×)`);
      if (t > r.time_limit_s) errs.push(`time over ${r.time_limit_s} s`);
      const e = $("studyerrors");
      e.textContent = errs.length ? errs.join(" · ") : "no errors";
      e.className = errs.length ? "err" : "ok";
      $("studytime").className = t > r.time_limit_s ? "big err" : "big";
    }
  }
  requestAnimationFrame(tick);
}

function ended(complete) {
  study.ended = true;
  window.mdt.opEnded = true;  // no reconnecting: the study's console is gone
  $("studybox").hidden = true; $("studywait").hidden = true;
  $("viewtitle").textContent = complete ? "Thank you" : "The study has stopped";
  const body = $("viewbody");
  body.innerHTML = "";
  body.appendChild(el("p", {}, complete ? "The study is complete. You can close this page."
                                        : "Please tell the experimenter. Your answers so far are saved."));
  $("viewsubmit").hidden = true;
  $("view").hidden = false;
}

window.mdtExtension = (m) => {
  if (m.type === "hello" && m.study) { document.body.classList.add("study"); between(); }
  if (m.type === "view" && m.view && /^(rating|likert)-/.test(m.view.id)) {  // long labels: one per line
    document.querySelectorAll("#viewbody .choice").forEach((row) => row.classList.add("column"));
  }
  if (m.type !== "study") return;
  if (m.phase === "round") showRound(m);
  else if (m.phase === "between") between();
  else if (m.phase === "view") { $("studywait").hidden = true; $("studybox").hidden = true; }
  else if (m.phase === "ended") ended(m.complete);
};

function requireAnswers(ev) {  // capture phase: before console.js sends the response
  if (!document.body.classList.contains("study") || ev.target.id !== "viewsubmit") return;
  const rows = [...document.querySelectorAll("#viewbody .choice")];
  const missing = rows.filter((r) => !r.querySelector("button.on"));
  let hint = $("studyhint");
  if (!missing.length) { if (hint) hint.remove(); return; }
  ev.stopImmediatePropagation(); ev.preventDefault();
  if (!hint) { hint = el("p", { id: "studyhint", class: "err" }); $("viewbody").appendChild(hint); }
  hint.textContent = missing.length === 1 && rows.length === 1 ? "Please choose an answer." :
    "Please choose an answer for every question.";
}

window.addEventListener("DOMContentLoaded", () => {
  build();
  document.addEventListener("click", requireAnswers, true);
  requestAnimationFrame(tick);
});
