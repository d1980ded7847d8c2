// polyc dashboard. Reads a run's topics (docs/topics.md) through a Zenoh router's REST
// plugin: Server-Sent Events for what is published from now on, one plain GET at start
// for what the certifier already has (its latest certificate and picture). Every SSE
// event is named after the sample kind (PUT) and its data is {key, value, encoding,
// timestamp}: value is the parsed JSON for application/json, base64 for image/png.
"use strict";

const params = new URLSearchParams(location.search);
const ROUTER = (params.get("router") ||
  (location.protocol.startsWith("http") ? `${location.protocol}//${location.hostname}:8000`
                                         : "http://127.0.0.1:8000")).replace(/\/+$/, "");
const RUN = params.get("run") || "*";
const PREFIX = `polyc/${RUN}`;

const $ = (id) => document.getElementById(id);
const fmt = (x, digits = 1) => (x === null || x === undefined ? "–" : x.toFixed(digits));
const pct = (x) => (x === null || x === undefined ? "–" : `${(100 * x).toFixed(2)}%`);
const steps = (n) => n.toLocaleString("en-US");

const curves = new Map();   // run -> [[env_steps, mean_return], ...] (training episodes)
const evals = new Map();    // run -> [[env_steps, mean_return], ...] (polyc up's evaluations)
let shownCert = null;
let events = 0;

// ---- incoming samples -------------------------------------------------------------

function onLearner(m) {
  if (!curves.has(m.run)) curves.set(m.run, []);
  if (m.mean_return !== null) curves.get(m.run).push([m.env_steps, m.mean_return]);
  $("run").textContent = RUN === "*" ? [...curves.keys()].join(", ") : RUN;
  $("policy-version").textContent = m.policy_version;
  $("env-steps").textContent = steps(m.env_steps);
  $("mean-return").textContent = fmt(m.mean_return);
  $("workers").textContent = m.workers_seen.length ? m.workers_seen.join(", ") : "–";
  $("steps-per-s").textContent = steps(Math.round(m.steps_per_s));
  scheduleDraw();
}

function onEval(m) {
  if (!evals.has(m.run)) evals.set(m.run, []);
  evals.get(m.run).push([m.env_steps, m.mean_return]);
  $("eval-return").textContent = fmt(m.mean_return);
  scheduleDraw();
}

// What a certificate's verdict is worth (docs/certificate.md): `sound` is a proof over
// the whole continuum, `heuristic` a check at cell centres or samples. Certificates of
// schema 2 carry no soundness; they were all heuristic.
const soundnessOf = (c) => c.soundness || "heuristic";
const SOUNDNESS_TEXT = {
  sound: { validated: "(sound proof)", not_validated: "(no sound proof)" },
  heuristic: { validated: "(heuristic)", not_validated: "(heuristic)" },
};

function onCertificate(c) {
  // The GET at start may answer after a newer certificate arrived as an event; and a
  // checkpoint's quick heuristic certificate never replaces its sound one.
  if (shownCert && shownCert.run === c.run) {
    if (c.checkpoint_version < shownCert.checkpoint_version) return;
    if (c.checkpoint_version === shownCert.checkpoint_version &&
        soundnessOf(shownCert) === "sound" && soundnessOf(c) !== "sound") return;
  }
  shownCert = c;
  const soundness = soundnessOf(c);
  const sound = soundness === "sound";
  $("certificate").dataset.verdict = c.verdict;
  $("certificate").dataset.soundness = soundness;
  $("certificate").dataset.run = c.run;
  $("certificate").dataset.version = c.checkpoint_version;
  $("cert-version").textContent = `(${c.run}, checkpoint ${c.checkpoint_version})`;
  $("verdict-word").textContent = c.verdict === "validated" ? "validated" : "not validated";
  $("soundness").textContent =
    (SOUNDNESS_TEXT[soundness] || {})[c.verdict] || `(${soundness})`;
  $("claim").textContent = c.claim || "";
  $("claim").title = c.claim ? "the certificate's claim (click to show it whole)" : "";
  $("c1").textContent = c.c1 === null ? "–" : c.c1.toPrecision(4);
  $("c2").textContent = c.c2 === null ? "–" : c.c2.toPrecision(4);
  // Sound: the volume of the proven boxes. Heuristic: a count of cell centres (samples).
  $("certified-label").textContent = sound ? "certified volume (proven)" : "certified cells (count)";
  $("certified").textContent = pct(c.certified_volume_fraction);
  $("empirical").textContent = pct(c.empirical_roa_fraction);
  $("ratio").textContent = c.empirical_roa_fraction > 0
    ? (c.certified_volume_fraction / c.empirical_roa_fraction).toFixed(3) : "–";
  $("mc").textContent = `${pct(c.mc_success_fraction)} of ${c.mc_trials}` +
    (c.mc_success_lower_bound == null ? ""
      : ` (≥ ${pct(c.mc_success_lower_bound)} at ${Math.round(100 * c.mc_confidence)}%)`);
  $("created").textContent = c.created;
  $("reasons").replaceChildren(...c.reasons.map((r) => {
    const li = document.createElement("li");
    li.textContent = r;
    return li;
  }));
}

function onPicture(sample) {
  if (!sample.key.endsWith("/landscape") || sample.encoding !== "image/png") return;
  const img = $("landscape");
  img.src = `data:image/png;base64,${sample.value}`;
  img.hidden = false;
  img.dataset.key = sample.key;
  $("no-picture").hidden = true;
}

function route(sample) {
  const [, , topic, role] = sample.key.split("/");   // polyc/<run>/<topic>/...
  if (topic === "metrics" && role === "learner") onLearner(sample.value);
  else if (topic === "metrics" && role === "eval") onEval(sample.value);
  else if (topic === "certificates") onCertificate(sample.value);
  else if (topic === "pictures") onPicture(sample);
}

function setStatus(state, text) {
  $("status").dataset.state = state;
  $("status").textContent = text;
}

function subscribe(keyExpr) {
  const source = new EventSource(`${ROUTER}/${keyExpr}`);
  source.addEventListener("PUT", (e) => {
    events += 1;
    route(JSON.parse(e.data));
    setStatus("live", `live via ${ROUTER} · ${events} samples · last ${new Date().toLocaleTimeString("en-GB")}`);
  });
  source.onopen = () => { if (!events) setStatus("live", `live via ${ROUTER} · waiting for samples`); };
  source.onerror = () => setStatus("error", `cannot reach ${ROUTER}/${keyExpr} (retrying)`);
  return source;
}

async function latest(keyExpr) {
  try {
    const r = await fetch(`${ROUTER}/${keyExpr}`, { headers: { Accept: "application/json" } });
    if (r.ok) (await r.json()).forEach(route);
  } catch (e) {
    setStatus("error", `cannot reach ${ROUTER}: ${e}`);
  }
}

// ---- the learning curve (SVG) ------------------------------------------------------

const SVG = "http://www.w3.org/2000/svg";
const COLORS = ["#1f5fbf", "#c2410c", "#137333", "#7e22ce", "#b42318", "#0e7490"];
let drawPending = false;

function scheduleDraw() {
  if (!drawPending) { drawPending = true; requestAnimationFrame(draw); }
}

function el(name, attrs, text) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

// About five round tick values covering [lo, hi].
function ticks(lo, hi) {
  const span = hi - lo || 1;
  const raw = span / 5, mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw);
  const out = [];
  for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9 * span; t += step) out.push(t);
  return out;
}

// Tick labels: as many decimals as the step needs; env steps in thousands.
const label = (v, step) => (+v.toFixed(Math.max(0, -Math.floor(Math.log10(step))))).toString();
const kilo = (v, step) => (step >= 1000 && v ? `${label(v / 1000, step / 1000)}k` : label(v, step));
const stepOf = (ts) => (ts.length > 1 ? ts[1] - ts[0] : 1);

function draw() {
  drawPending = false;
  const svg = $("curve");
  const W = 640, H = 320, L = 60, R = 16, T = 12, B = 40;
  // Training-return curves solid, evaluation curves dashed, one colour per run.
  const runs = [...new Set([...curves.keys(), ...evals.keys()])];
  const series = runs.flatMap((run, i) => [
    { run, i, pts: curves.get(run) || [], eval: false },
    { run, i, pts: evals.get(run) || [], eval: true },
  ]);
  const all = series.flatMap((s) => s.pts);
  svg.replaceChildren();
  svg.dataset.points = all.length;
  if (!all.length) {
    // mean_return is null until an episode from the reset distribution ends, and always
    // when every episode starts uniformly over the domain (polyc up's default).
    const why = curves.size ? "learner metrics arrive without a mean return (no episode from the reset distribution yet)"
                            : "waiting for learner or evaluation metrics…";
    svg.append(el("text", { x: W / 2, y: H / 2, "text-anchor": "middle", class: "tick" }, why));
    return;
  }
  const x0 = 0, x1 = Math.max(...all.map((p) => p[0]));
  let y0 = Math.min(...all.map((p) => p[1])), y1 = Math.max(...all.map((p) => p[1]));
  if (y1 - y0 < 1) { y0 -= 1; y1 += 1; }
  const pad = 0.05 * (y1 - y0);   // keep the curve off the frame
  y0 -= pad; y1 += pad;
  const sx = (x) => L + ((x - x0) / (x1 - x0 || 1)) * (W - L - R);
  const sy = (y) => T + (1 - (y - y0) / (y1 - y0)) * (H - T - B);
  const yt = ticks(y0, y1), xt = ticks(x0, x1);
  for (const t of yt) {
    svg.append(el("line", { x1: L, x2: W - R, y1: sy(t), y2: sy(t), class: "grid" }));
    svg.append(el("text", { x: L - 6, y: sy(t) + 4, "text-anchor": "end", class: "tick" }, label(t, stepOf(yt))));
  }
  for (const t of xt) {
    svg.append(el("text", { x: sx(t), y: H - B + 16, "text-anchor": "middle", class: "tick" }, kilo(t, stepOf(xt))));
  }
  svg.append(el("line", { x1: L, x2: L, y1: T, y2: H - B, class: "axis" }));
  svg.append(el("line", { x1: L, x2: W - R, y1: H - B, y2: H - B, class: "axis" }));
  svg.append(el("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle", class: "label" }, "env steps"));
  svg.append(el("text", { x: 14, y: (T + H - B) / 2, "text-anchor": "middle", class: "label",
                          transform: `rotate(-90 14 ${(T + H - B) / 2})` }, "mean return"));
  for (const { run, i, pts, eval: isEval } of series) {
    if (!pts.length) continue;
    const sorted = [...pts].sort((a, b) => a[0] - b[0]);
    const d = sorted.map(([x, y], j) => `${j ? "L" : "M"}${sx(x).toFixed(1)},${sy(y).toFixed(1)}`).join("");
    const path = el("path", { d, class: isEval ? "series eval" : "series", stroke: COLORS[i % COLORS.length] });
    path.append(el("title", {}, isEval ? `${run}: evaluation return` : `${run}: training return`));
    svg.append(path);
  }
}

// ---- start ----------------------------------------------------------------------------

$("run").textContent = RUN === "*" ? "(every run)" : RUN;
$("claim").addEventListener("click", () => $("claim").classList.toggle("whole"));
draw();
subscribe(`${PREFIX}/metrics/learner/**`);
subscribe(`${PREFIX}/metrics/eval/**`);
subscribe(`${PREFIX}/certificates/**`);
subscribe(`${PREFIX}/pictures/**`);
latest(`${PREFIX}/certificates/**`);
latest(`${PREFIX}/pictures/landscape`);
