// The operators' dashboard. It computes nothing: it shows what the TubeWatch API returns
// (same origin, /api/v1) and sends the operator's token as Authorization: Bearer. The token
// lives in sessionStorage, so it goes with the tab. API text is put in the page with
// textContent only, never as HTML.
"use strict";

const API = "/api/v1";
const TOKEN_KEY = "tubewatch.token";
const POLL_MS = 2000;
const REVIEW_ACTIONS = [
  ["acknowledged", "Acknowledge"],
  ["false_positive", "False positive"],
  ["resolved", "Resolved"],
];

const $ = (id) => document.getElementById(id);
const state = { selected: null, comparisons: new Map(), detailStatus: null, timer: null };

class ApiError extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

function token() { return sessionStorage.getItem(TOKEN_KEY); }

async function api(path, options = {}) {
  const headers = Object.assign({}, options.headers || {}, { Authorization: `Bearer ${token()}` });
  if (options.json !== undefined) {
    headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(options.json);
  }
  const response = await fetch(API + path, Object.assign({}, options, { headers }));
  if (response.status === 401) { signOut("Your token was refused; sign in again."); throw new ApiError(401, "signed out"); }
  if (!response.ok) {
    let detail = response.statusText;
    try { detail = (await response.json()).detail || detail; } catch (_) { /* not JSON */ }
    throw new ApiError(response.status, typeof detail === "string" ? detail : JSON.stringify(detail));
  }
  return options.raw ? response : response.json();
}

function make(tag, attrs = {}, text) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("data-")) node.setAttribute(k, v);
    else node[k] = v;
  }
  if (text !== undefined) node.textContent = text;
  return node;
}

const mm = (m) => (m === null || m === undefined ? "-" : `${(1000 * m).toFixed(1)} mm`);
const pct = (f) => `${Math.round(100 * (f || 0))} %`;

// --- sign in ---------------------------------------------------------------------------

function showSignIn(message) {
  $("app").hidden = true; $("sign-out").hidden = true; $("who").textContent = "";
  $("sign-in").hidden = false; $("sign-in-error").textContent = message || "";
  $("token").focus();
}

function signOut(message) {
  sessionStorage.removeItem(TOKEN_KEY);
  if (state.timer) clearInterval(state.timer);
  state.timer = null;
  showSignIn(message);
}

async function signIn(event) {
  event.preventDefault();
  const value = $("token").value.trim();
  if (!value) return;
  sessionStorage.setItem(TOKEN_KEY, value);
  $("token").value = "";
  await start();
}

async function start() {
  try {
    const me = await api("/auth/me");
    if (me.role === "mover") { signOut("This is a mover token; the dashboard needs an operator token."); return; }
    $("who").textContent = `${me.name} (${me.role})`;
    await loadTree();
    await refreshRuns();
  } catch (err) {
    if (err.status !== 401) showSignIn(`Could not load: ${err.message}`);
    return;
  }
  $("sign-in").hidden = true; $("app").hidden = false; $("sign-out").hidden = false;
  if (!state.timer) state.timer = setInterval(poll, POLL_MS);
  const wanted = Number(new URLSearchParams(location.hash.slice(1)).get("comparison"));
  if (wanted) selectComparison(wanted);
}

// --- tubes, segments, comparisons -----------------------------------------------------

async function loadTree() {
  const tubes = await api("/tubes?limit=100");
  const body = $("tree-body");
  const parts = [];
  for (const tube of tubes.data) {
    const details = make("details", { class: "tree-tube", open: true, "data-tube-id": tube.id });
    details.appendChild(make("summary", {}, tube.name));
    const segments = await api(`/tubes/${tube.id}/segments?limit=100`);
    if (!segments.data.length) details.appendChild(make("p", { class: "muted" }, "no segments"));
    for (const seg of segments.data) {
      const sd = make("details", { class: "tree-segment", open: true, "data-segment-id": seg.id });
      sd.appendChild(make("summary", {},
        `${seg.name} (${seg.chainage_start_m.toFixed(1)} - ${seg.chainage_end_m.toFixed(1)} m)`));
      const list = make("ul", { class: "comparisons", "data-segment-id": seg.id });
      sd.appendChild(list);
      details.appendChild(sd);
    }
    parts.push(details);
  }
  body.replaceChildren(...(parts.length ? parts : [make("p", { class: "muted" }, "No tubes yet.")]));
  await refreshComparisons();
}

async function refreshComparisons() {
  for (const list of document.querySelectorAll("ul.comparisons")) {
    const rows = await api(`/segments/${list.dataset.segmentId}/comparisons?limit=50`);
    if (!rows.data.length && !list.children.length) {
      list.replaceChildren(make("li", { class: "muted" }, "no comparisons"));
    }
    for (const c of rows.data) {
      state.comparisons.set(c.id, c);
      let item = list.querySelector(`[data-comparison-id="${c.id}"]`);
      if (!item) {
        list.querySelector("li.muted")?.remove();
        item = make("li", { class: "comparison-item", tabIndex: 0, "data-comparison-id": c.id });
        item.append(make("span", { class: "label" }), make("span", { class: "badge status" }),
          make("progress", { max: 1 }));
        item.addEventListener("click", () => selectComparison(c.id));
        item.addEventListener("keydown", (e) => { if (e.key === "Enter") selectComparison(c.id); });
        list.appendChild(item);
      }
      item.querySelector(".label").textContent =
        `#${c.id} ${c.created_at.slice(0, 16).replace("T", " ")} | ${c.anomaly_count} anomalies`;
      const badge = item.querySelector(".status");
      badge.textContent = c.status; badge.className = `badge status ${c.status}`;
      const bar = item.querySelector("progress");
      bar.value = c.progress; bar.title = `${c.stage} ${pct(c.progress)}`;
      item.classList.toggle("selected", c.id === state.selected);
    }
  }
}

// A run in progress: where the mover is, what it has stored, what is being compared.
async function refreshRuns() {
  const runs = await api("/runs");
  const body = $("runs-body");
  if (!runs.data.length) { body.replaceChildren(make("p", { class: "muted" }, "No runs yet.")); return; }
  body.replaceChildren(...runs.data.slice(0, 10).map((r) => {
    const phase = r.error ? "failed" : r.ended ? "ended" : r.connected ? "streaming" : "waiting";
    const badge = phase === "failed" ? "failed" : phase === "ended" ? "done" : "running";
    const item = make("div", { class: "run", "data-run-id": r.run_id });
    item.append(
      make("span", { class: `badge status ${badge}` }, phase),
      make("span", { class: "label" },
        ` ${r.run_id.slice(0, 12)} | chainage ${(r.mover_chainage_m ?? 0).toFixed(1)} m | ` +
        `${r.segments_done} segments | comparisons ${r.comparisons_queued} queued, ${r.comparisons_done} done`));
    return item;
  }));
}

async function poll() {
  if (!token() || document.hidden) return;
  try {
    await refreshRuns();
    await refreshComparisons();
    if (state.selected !== null && state.detailStatus !== "done" && state.detailStatus !== "failed") {
      await showComparison(state.selected, false);
    }
  } catch (err) {
    if (err.status !== 401) console.warn("poll failed", err);
  }
}

// --- one comparison --------------------------------------------------------------------

async function selectComparison(id) {
  state.selected = id;
  history.replaceState(null, "", `#comparison=${id}`);
  document.querySelectorAll(".comparison-item").forEach((el) =>
    el.classList.toggle("selected", Number(el.dataset.comparisonId) === id));
  const frame = $("viewer");
  frame.hidden = true; frame.removeAttribute("src");
  $("viewer-new-tab").hidden = true; $("viewer-error").textContent = "";
  await showComparison(id, true);
}

async function showComparison(id, full) {
  const c = await api(`/comparisons/${id}`);
  if (state.selected !== id) return;
  const wasFinished = state.detailStatus === "done";
  state.detailStatus = c.status;
  $("detail-empty").hidden = true; $("detail-body").hidden = false;
  $("comparison-title").textContent = `Comparison ${c.id}`;
  $("comparison-subtitle").textContent =
    `segment ${c.segment_id}, scan ${c.scan_id} against reference ${c.reference_scan_id}, ` +
    `threshold ${mm(c.threshold_m)}, requested by ${c.trigger}`;
  const badge = $("status");
  badge.textContent = c.status; badge.className = `badge ${c.status}`;
  $("progress").value = c.progress;
  $("stage").textContent = c.status === "done" ? "" : `${c.stage} ${pct(c.progress)}`;
  $("comparison-error").textContent = c.error || "";
  const done = c.status === "done";
  for (const b of ["download-pdf", "open-viewer"]) $(b).disabled = !done;
  if (!full && (wasFinished || !done)) return;
  showRegistration(c);
  await showAnomalies(c);
  if (done) await Promise.all([showDeviation(c), showTube(c)]);
  else for (const p of ["deviation-plot", "diameter-plot", "gradient-plot"]) $(p).replaceChildren();
}

function showRegistration(c) {
  const box = $("registration");
  const r = c.registration;
  if (!r) { box.replaceChildren(make("p", { class: "muted" }, "Not registered yet.")); return; }
  const dl = make("dl", { class: "facts" });
  const fact = (k, v) => { dl.append(make("dt", {}, k), make("dd", {}, v)); };
  const ratio = r.alignment_error_m !== null ? r.alignment_error_m / c.threshold_m : null;
  const meter = make("span", { class: `meter ${ratio !== null && ratio > 0.5 ? "bad" : ""}` });
  meter.appendChild(make("span", { style: `width:${Math.min(100, 100 * (ratio || 0)).toFixed(0)}%` }));
  fact("alignment error", `${mm(r.alignment_error_m)} of the ${mm(c.threshold_m)} threshold`);
  dl.append(make("dt", {}, ""), (() => { const dd = make("dd"); dd.appendChild(meter); return dd; })());
  fact("RMSE", mm(r.rmse_m));
  fact("converged", r.converged ? "yes" : "no");
  fact("method", r.method || "-");
  fact("ICP iterations", String(r.iterations ?? "-"));
  fact("inliers", r.n_inliers !== undefined ? Number(r.n_inliers).toLocaleString() : "-");
  fact("along-track scale correction",
    r.scale_x !== undefined ? `${(1e6 * Number(r.scale_x)).toFixed(0)} ppm` : "-");
  if (r.degenerate_axes && r.degenerate_axes.length) fact("degenerate axes", r.degenerate_axes.join(", "));
  if (r.notes && r.notes.length) fact("notes", r.notes.join("; "));
  if (c.timings_s && c.timings_s.total) fact("run time", `${c.timings_s.total.toFixed(1)} s`);
  box.replaceChildren(dl);
}

async function showAnomalies(c) {
  const rows = (await api(`/comparisons/${c.id}/anomalies?limit=1000`)).data;
  state.anomalies = rows;
  const body = $("anomalies").querySelector("tbody");
  body.replaceChildren(...rows.map(anomalyRow));
  $("anomalies-empty").hidden = rows.length > 0;
}

function anomalyRow(a) {
  const tr = make("tr", { "data-anomaly-id": a.id });
  const size = a.bbox_max.map((hi, i) => ((hi - a.bbox_min[i]) * 100).toFixed(0)).join(" x ");
  tr.append(
    make("td", {}, String(a.index)),
    make("td", {}, a.kind),
    make("td", { class: `sev-${a.severity}` }, a.severity + (a.in_envelope ? " (envelope)" : "")),
    make("td", { class: "num" }, a.chainage_m.toFixed(3)),
    make("td", {}, size),
    make("td", { class: "num" }, (1000 * a.max_deviation_m).toFixed(1)),
  );
  const review = make("td");
  review.appendChild(make("span", { class: `badge review-status ${a.review_status}` },
    a.review_status.replace("_", " ")));
  if (a.reviewed_by) review.appendChild(make("div", { class: "muted" }, `by ${a.reviewed_by}`));
  const actions = make("td", { class: "actions" });
  for (const [status, label] of REVIEW_ACTIONS) {
    const b = make("button", { type: "button", disabled: a.review_status === status, "data-action": status }, label);
    b.addEventListener("click", () => setReview(a.id, status, tr));
    actions.appendChild(b);
  }
  tr.append(review, actions);
  return tr;
}

async function setReview(id, status, tr) {
  tr.querySelectorAll("button").forEach((b) => { b.disabled = true; });
  try {
    const updated = await api(`/anomalies/${id}`, { method: "PATCH", json: { review_status: status } });
    tr.replaceWith(anomalyRow(updated));
  } catch (err) {
    tr.querySelectorAll("button").forEach((b) => { b.disabled = b.dataset.action === status; });
    alert(`Review not saved: ${err.message}`);
  }
}

async function showDeviation(c) {
  const p = await api(`/comparisons/${c.id}/deviation-profile`);
  TubePlots.linePlot($("deviation-plot"), {
    xs: p.chainage_m,
    series: [
      { ys: p.comparison_max_mm, cls: "s-cmp" },
      { ys: p.reference_max_mm, cls: "s-ref" },
      { ys: p.comparison_p95_mm, cls: "s-p95" },
    ],
    hlines: [{ y: p.threshold_mm, cls: "thr", label: `threshold ${p.threshold_mm.toFixed(0)} mm` }],
    markers: (state.anomalies || []).map((a) => ({ x: a.chainage_m, label: `#${a.index}` })),
    xLabel: "chainage [m]", yLabel: "|deviation| [mm]", yMin: 0,
  });
}

async function showTube(c) {
  let t;
  try { t = await api(`/comparisons/${c.id}/tube-profile`); } catch (err) {
    $("tube-summary").textContent = `No tube profile: ${err.message}`; return;
  }
  const diameter = t.diameter_m.map((v) => (v === null ? null : 1000 * v));
  TubePlots.linePlot($("diameter-plot"), {
    xs: t.chainage_m, series: [{ ys: diameter, cls: "s-line" }], width: 460,
    xLabel: "chainage [m]", yLabel: "diameter [mm]",
  });
  TubePlots.linePlot($("gradient-plot"), {
    xs: t.chainage_m, series: [{ ys: t.gradient_percent, cls: "s-line" }],
    hlines: [{ y: 0, cls: "grid" }], width: 460, xLabel: "chainage [m]", yLabel: "gradient [%]",
  });
  const s = t.summary || {};
  const parts = [];
  if (s.gradient_percent !== null && s.gradient_percent !== undefined) parts.push(`mean gradient ${s.gradient_percent.toFixed(3)} %`);
  if (s.diameter_m && s.diameter_m.mean) parts.push(`diameter ${mm(s.diameter_m.min)} to ${mm(s.diameter_m.max)}`);
  if (s.ovality && s.ovality.mean !== null) parts.push(`ovality ${(100 * s.ovality.mean).toFixed(1)} %`);
  if (s.min_clearance_m !== null && s.min_clearance_m !== undefined) parts.push(`minimum envelope clearance ${mm(s.min_clearance_m)}`);
  $("tube-summary").textContent = parts.join(", ");
}

// --- viewer and reports ----------------------------------------------------------------

async function openViewer() {
  if (state.selected === null) return;
  $("viewer-error").textContent = "";
  try {
    const link = await api(`/comparisons/${state.selected}/viewer-link`, { method: "POST" });
    const frame = $("viewer");
    frame.src = link.url; frame.hidden = false;
    const a = $("viewer-new-tab"); a.href = link.url; a.hidden = false;
  } catch (err) {
    if (err.status !== 401) $("viewer-error").textContent = `No viewer link: ${err.message}`;
  }
}

async function download(kind) {
  if (state.selected === null) return;
  const response = await api(`/comparisons/${state.selected}/report.${kind}`, { raw: true });
  const blob = await response.blob();
  const url = URL.createObjectURL(blob);
  const a = make("a", { href: url, download: `comparison-${state.selected}.${kind}` });
  document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

document.addEventListener("DOMContentLoaded", () => {
  $("sign-in-form").addEventListener("submit", signIn);
  $("sign-out").addEventListener("click", () => signOut(""));
  $("open-viewer").addEventListener("click", openViewer);
  $("download-csv").addEventListener("click", () => download("csv").catch((e) => alert(e.message)));
  $("download-pdf").addEventListener("click", () => download("pdf").catch((e) => alert(e.message)));
  if (token()) start(); else showSignIn("");
});
