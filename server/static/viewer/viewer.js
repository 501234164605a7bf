// The vsplan plan viewer: plans with the service's POST /plan and draws the plan in SVG.
// No library and no other host: everything it loads is served by the service.
// document.body.dataset.state is "idle", "planning", "planned" or "error" (for tests).
"use strict";
(function () {
  const SVGNS = "http://www.w3.org/2000/svg";
  const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
    "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
  const SCENE_ONLY = ["points", "truth", "faces", "initial_pose", "name"];
  const MAX_DISTANCE_SAMPLES = 1500;
  const $ = (id) => document.getElementById(id);
  const color = (j) => COLORS[j % COLORS.length];
  const state = {
    plannerFields: ["camera", "initial", "desired", "plane", "occlusions"],
    request: null, plan: null, faces: {}, distances: null, t: 0, playing: false,
  };

  function el(name, attrs, parent) {
    const node = document.createElementNS(SVGNS, name);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
    if (parent) parent.appendChild(node);
    return node;
  }
  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
  function setState(s) { document.body.dataset.state = s; }
  function status(text) { $("status").textContent = text; }
  function fmt(x, digits) {
    if (x === null || x === undefined) return "–";
    if (typeof x === "number") return Number.isFinite(x) ? x.toFixed(digits ?? 2) : String(x);
    if (Array.isArray(x)) return x.map((v) => fmt(v, digits)).join(", ");
    return String(x);
  }

  // -- the service -------------------------------------------------------------------
  async function getJSON(url) {
    const r = await fetch(url);
    if (!r.ok) throw await serviceError(r);
    return r.json();
  }
  async function postJSON(url, body) {
    const r = await fetch(url, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    if (!r.ok) throw await serviceError(r);
    return r.json();
  }
  async function serviceError(r) {
    let detail = null;
    try { detail = (await r.json()).detail; } catch (e) { /* not JSON */ }
    const err = new Error(detail && detail.message ? detail.message : `HTTP ${r.status}`);
    err.status = r.status;
    err.detail = detail;
    return err;
  }
  function showError(err) {
    const box = $("error");
    const d = err.detail || {};
    const parts = [err.status ? `HTTP ${err.status}` : "", d.code || "", err.message];
    let text = parts.filter(Boolean).join(" · ");
    if (d.field) text += `\nfield: ${d.field}`;
    if (d.reason) text += `\nreason: ${d.reason}`;
    box.textContent = text;
    box.hidden = false;
    setState("error");
    status("No plan: see the error.");
  }

  // -- splines (scipy's PPoly layout: c[k][interval][column], breaks x) ----------------
  function ppolyAt(x, c, t) {
    const last = x.length - 1;
    const tt = Math.min(Math.max(t, x[0]), x[last]);
    let lo = 0, hi = last - 1;
    while (lo < hi) {  // the interval i with x[i] <= tt < x[i + 1] (the last one closed)
      const mid = (lo + hi + 1) >> 1;
      if (x[mid] <= tt) lo = mid; else hi = mid - 1;
    }
    const dt = tt - x[lo];
    const out = c[0][lo].slice();
    for (let k = 1; k < c.length; k++) {
      const ck = c[k][lo];
      for (let col = 0; col < out.length; col++) out[col] = out[col] * dt + ck[col];
    }
    return out;
  }
  function featuresAt(t) {
    const s = state.plan.spline;
    const flat = ppolyAt(s.breaks, s.features_coefficients, t);
    const pts = [];
    for (let j = 0; j < flat.length / 2; j++) pts.push([flat[2 * j], flat[2 * j + 1]]);
    return pts;
  }
  function distanceIndex(t) {  // the sample of the distances at or before t
    const times = state.distances.times;
    let lo = 0, hi = times.length - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (times[mid] <= t) lo = mid; else hi = mid - 1;
    }
    return lo;
  }

  // -- drawing -------------------------------------------------------------------------
  function drawStatic() {
    const req = state.request, plan = state.plan;
    const W = req.camera.width, H = req.camera.height;
    const svg = $("image");
    const pad = Math.max(W, H) * 0.04;
    svg.setAttribute("viewBox", `${-pad} ${-pad} ${W + 2 * pad} ${H + 2 * pad}`);
    const rect = $("image-rect");
    rect.setAttribute("width", W);
    rect.setAttribute("height", H);
    for (const id of ["trajectories", "initial-marks", "desired-marks", "labels"]) clear($(id));
    const n = req.initial.length;
    const r = Math.max(W, H) / 130;
    for (let j = 0; j < n; j++) {
      const pts = plan.features.map((f) => f[j]);
      const d = "M" + pts.map((p) => `${p[0].toFixed(2)} ${p[1].toFixed(2)}`).join(" L");
      el("path", { d, class: "trajectory", stroke: color(j), "data-mark": j }, $("trajectories"));
      const [ui, vi] = plan.features[0][j];  // pixels, whatever the request's coordinates
      el("circle", { cx: ui, cy: vi, r, class: "mark-initial", stroke: color(j) }, $("initial-marks"));
      const [ud, vd] = plan.features[plan.features.length - 1][j];
      el("path", {
        d: `M${ud - r} ${vd} H${ud + r} M${ud} ${vd - r} V${vd + r}`,
        class: "mark-desired", stroke: color(j),
      }, $("desired-marks"));
      const label = el("text", { x: ui + 1.3 * r, y: vi - 1.3 * r, class: "mark-label" }, $("labels"));
      label.textContent = String(j);
    }
    drawCharts();
  }

  function drawAt(t) {
    state.t = t;
    const pts = featuresAt(t);
    const r = Math.max(state.request.camera.width, state.request.camera.height) / 160;
    const cur = $("current-marks");
    clear(cur);
    pts.forEach((p, j) => el("circle", {
      cx: p[0], cy: p[1], r, class: "mark-current", fill: color(j), "data-mark": j,
    }, cur));
    const faces = $("faces");
    clear(faces);
    for (const [name, idx] of Object.entries(state.faces || {})) {
      if (!Array.isArray(idx) || idx.some((i) => !pts[i])) continue;
      el("polygon", { points: idx.map((i) => pts[i].join(",")).join(" "), class: "face",
        "data-face": name }, faces);
    }
    const occ = $("occlusions");
    clear(occ);
    const k = state.distances ? distanceIndex(t) : 0;
    (state.request.occlusions || []).forEach((c, q) => {
      const d = state.distances ? state.distances.occlusion_px[k][q] : null;
      const bad = d !== null && d < c.min_distance;
      el("polygon", {
        points: c.polygon.map((i) => pts[i].join(",")).join(" "),
        class: bad ? "occlusion violated" : "occlusion", "data-constraint": q,
      }, occ);
    });
    const T = state.plan.times[state.plan.times.length - 1];
    $("time-label").textContent = `t = ${t.toFixed(2)} s of ${T.toFixed(2)} s`;
    for (const id of ["chart-rho", "chart-dist"]) {
      const cursor = $(id).querySelector(".cursor");
      if (cursor) {
        const x = cursor.dataset.x0 * 1 + (t / T) * cursor.dataset.w;
        cursor.setAttribute("x1", x);
        cursor.setAttribute("x2", x);
      }
    }
  }

  function chart(svg, series, ylabel, hlines, times) {
    clear(svg);
    const W = 460, H = 170, L = 52, R = 8, Tp = 8, B = 30;
    const T = times[times.length - 1] || 1;
    let lo = Infinity, hi = -Infinity;
    for (const s of series) for (const v of s.values) if (Number.isFinite(v)) {
      lo = Math.min(lo, v); hi = Math.max(hi, v);
    }
    for (const h of hlines || []) { lo = Math.min(lo, h.value); hi = Math.max(hi, h.value); }
    if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
    const X = (t) => L + (t / T) * (W - L - R);
    const Y = (v) => Tp + (1 - (v - lo) / (hi - lo)) * (H - Tp - B);
    el("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, class: "axis" }, svg);
    el("line", { x1: L, y1: Tp, x2: L, y2: H - B, class: "axis" }, svg);
    const tick = (x, y, text, anchor) => {
      const node = el("text", { x, y, class: "tick", "text-anchor": anchor || "middle" }, svg);
      node.textContent = text;
    };
    tick(L, H - B + 12, "0");
    tick(W - R, H - B + 12, T.toFixed(1), "end");
    tick((L + W - R) / 2, H - 4, "t (s)");
    tick(L - 4, Tp + 8, hi.toPrecision(3), "end");
    tick(L - 4, H - B, lo.toPrecision(3), "end");
    const yl = el("text", { x: 10, y: (Tp + H - B) / 2, class: "tick", "text-anchor": "middle",
      transform: `rotate(-90 10 ${(Tp + H - B) / 2})` }, svg);
    yl.textContent = ylabel;
    for (const h of hlines || []) {
      el("line", { x1: L, x2: W - R, y1: Y(h.value), y2: Y(h.value), stroke: h.color,
        "stroke-dasharray": "4 3" }, svg);
    }
    for (const s of series) {
      const pts = s.values.map((v, i) => `${X(times[i]).toFixed(1)},${Y(v).toFixed(1)}`);
      el("polyline", { points: pts.join(" "), class: "series", stroke: s.color,
        "stroke-width": s.width || 1.2, "data-series": s.name }, svg);
    }
    const c = el("line", { x1: L, x2: L, y1: Tp, y2: H - B, class: "cursor" }, svg);
    c.dataset.x0 = L;
    c.dataset.w = W - L - R;
  }

  function drawCharts() {
    const plan = state.plan;
    const n = state.request.initial.length;
    const rho = [];
    for (let j = 0; j < n; j++) {
      rho.push({ name: `rho-${j}`, color: color(j), values: plan.rho.map((r) => r[j]) });
    }
    chart($("chart-rho"), rho, "ρ = Z/d*", [], plan.times);
    const dist = [], lines = [];
    if (state.distances) {
      const b = state.distances.border_px;
      for (let j = 0; j < n; j++) {
        dist.push({ name: `border-${j}`, color: "#bbb", values: b.map((r) => r[j]) });
      }
      dist.push({ name: "border-min", color: "#000", width: 1.8,
        values: b.map((r) => Math.min(...r)) });
      (state.request.occlusions || []).forEach((c, q) => {
        dist.push({ name: `occlusion-${q}`, color: "#d01e1e", width: 1.8,
          values: state.distances.occlusion_px.map((r) => r[q]) });
        lines.push({ value: c.min_distance, color: "#d01e1e" });
      });
    }
    chart($("chart-dist"), dist, "distance (px)", lines,
      state.distances ? state.distances.times : plan.times);
    $("dist-note").textContent = state.distancesNote || "";
  }

  function showDiagnostics() {
    const plan = state.plan, d = plan.diagnostics;
    const rows = [
      ["method", plan.method],
      ["duration", `${fmt(plan.times[plan.times.length - 1])} s`],
      ["samples", plan.times.length],
      ["field iterations", d.iterations],
      ["escapes", d.escapes],
      ["min border clearance", `${fmt(d.min_border_px)} px`],
      ["min occlusion distance", `${fmt(d.min_occlusion_px)} px`],
      ["safety margin α", `${fmt(d.margin_px)} px`],
      ["timing law", d.timing ? `${d.timing.law} (${d.timing.boundary})` : "–"],
      ["planning time", `${fmt(d.planning_ms, 1)} ms`],
    ];
    if (d.refinement) {
      const r = d.refinement;
      rows.push(["NLP", `${r.kind}: ${r.accepted ? "accepted" : "not used"}` +
        (r.reason ? ` (${r.reason})` : "")]);
    }
    const dl = $("diagnostics");
    clear(dl);
    for (const [k, v] of rows) {
      const dt = document.createElement("dt"); dt.textContent = k; dl.appendChild(dt);
      const dd = document.createElement("dd"); dd.textContent = String(v); dl.appendChild(dd);
    }
    const ul = $("warnings");
    clear(ul);
    for (const w of plan.warnings.length ? plan.warnings : ["none"]) {
      const li = document.createElement("li"); li.textContent = w; ul.appendChild(li);
    }
    const a = $("download");
    if (a.href.startsWith("blob:")) URL.revokeObjectURL(a.href);
    a.href = URL.createObjectURL(new Blob([JSON.stringify(plan)], { type: "application/json" }));
    a.hidden = false;
  }

  // -- planning ------------------------------------------------------------------------
  async function planRequest(request, faces, label) {
    // only an object gets the option: anything else goes as it is, for the service to judge
    const isObject = request !== null && typeof request === "object" && !Array.isArray(request);
    const body = isObject ? Object.assign({}, request) : request;
    if (isObject && $("opt-refine").checked) body.refine = true;
    $("error").hidden = true;
    setState("planning");
    status(`Planning ${label}…`);
    stop();
    try {
      const plan = await postJSON("/plan", body);
      state.request = body;
      state.plan = plan;
      state.faces = faces || {};
      state.distances = null;
      state.distancesNote = "";
      // at most MAX_DISTANCE_SAMPLES samples (evenly, the last kept): the charts need no
      // more, and the body stays under the service's size limit
      const N = plan.times.length;
      const n = plan.features[0].length;  // ~40 bytes of JSON a mark and sample
      const most = Math.max(2, Math.min(MAX_DISTANCE_SAMPLES, Math.floor(15000 / n)));
      const stride = Math.max(1, Math.ceil(N / most));
      const idx = [];
      for (let i = 0; i < N; i += stride) idx.push(i);
      if (idx[idx.length - 1] !== N - 1) idx.push(N - 1);
      try {
        const d = await postJSON("/viewer/constraints",
          { request: body, features: idx.map((i) => plan.features[i]) });
        d.times = idx.map((i) => plan.times[i]);
        state.distances = d;
        if (stride > 1) state.distancesNote = `distances at every ${stride}th sample`;
      } catch (e) {  // the plan stands; say why its distance curves are missing
        state.distancesNote = `constraint distances not shown: ${e.message}`;
      }
      drawStatic();
      $("time").value = 0;
      drawAt(0);
      showDiagnostics();
      status(`${label}: ${plan.times.length} samples over ` +
        `${plan.times[plan.times.length - 1].toFixed(2)} s (${plan.method}).`);
      setState("planned");
    } catch (err) {
      showError(err);
    }
  }

  async function planScene(name) {
    if (!name) return;
    try {
      const scene = await getJSON(`/viewer/scenes/${encodeURIComponent(name)}`);
      $("request-text").value = JSON.stringify(scene.request, null, 1);
      await planRequest(scene.request, scene.faces, name);
    } catch (err) {
      showError(err);
    }
  }

  async function planText() {
    let doc;
    try {
      doc = JSON.parse($("request-text").value);
    } catch (e) {
      showError(new Error(`the text is not JSON: ${e.message}`));
      return;
    }
    if (doc && typeof doc === "object" && !Array.isArray(doc) &&
        SCENE_ONLY.some((k) => k in doc)) {
      const request = {};  // a scene file: the fields a planner may read
      for (const k of state.plannerFields) if (k in doc) request[k] = doc[k];
      await planRequest(request, doc.faces, doc.name || "the scene file");
    } else {
      await planRequest(doc, {}, "the request");
    }
  }

  // -- time ----------------------------------------------------------------------------
  function duration() { return state.plan ? state.plan.times[state.plan.times.length - 1] : 0; }
  function onSlider() {
    if (!state.plan) return;
    drawAt((duration() * Number($("time").value)) / 1000);
  }
  function stop() { state.playing = false; $("play").textContent = "▶"; }
  function play() {
    if (!state.plan) return;
    if (state.playing) { stop(); return; }
    state.playing = true;
    $("play").textContent = "❚❚";
    const T = duration();
    let t0 = performance.now() - (state.t >= T ? 0 : state.t * 1000);
    const step = (now) => {
      if (!state.playing) return;
      const t = Math.min((now - t0) / 1000, T);
      $("time").value = Math.round((t / T) * 1000);
      drawAt(t);
      if (t < T) requestAnimationFrame(step); else stop();
    };
    requestAnimationFrame(step);
  }

  // -- start ---------------------------------------------------------------------------
  async function start() {
    setState("idle");
    $("plan-scene").addEventListener("click", () => planScene($("scene-select").value));
    $("plan-text").addEventListener("click", planText);
    $("time").addEventListener("input", onSlider);
    $("play").addEventListener("click", play);
    $("request-file").addEventListener("change", async (ev) => {
      const file = ev.target.files[0];
      if (!file) return;
      $("request-text").value = await file.text();
      await planText();
    });
    try {
      const info = await getJSON("/viewer/scenes");
      state.plannerFields = info.planner_fields;
      for (const name of info.names) {
        const opt = document.createElement("option");
        opt.value = name; opt.textContent = name;
        $("scene-select").appendChild(opt);
      }
    } catch (err) {
      showError(err);
      return;
    }
    const wanted = new URLSearchParams(window.location.search).get("scene");
    if (wanted) {
      $("scene-select").value = wanted;
      await planScene(wanted);
    }
  }
  start();
})();
