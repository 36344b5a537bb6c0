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
const state = {
  selected: null, comparisons: new Map(), detailStatus: null, timer: null, role: null,
  view: null, tubes: [], segment: null,
};
const VIEWS = ["overview", "segment-view", "detail-empty", "detail-body"];
const day = (iso) => (iso ? iso.slice(0, 10) : "-");
const when = (iso) => (iso ? iso.slice(0, 16).replace("T", " ") : "-");
// Days since 1970 on a time axis: the date, and the time of day where ticks are closer than a day.
const dayTick = (v, step) => new Date(v * 86400000).toISOString().slice(5, step < 1 ? 16 : 10).replace("T", " ");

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
    state.role = me.role;
    await loadTree();
    await refreshRuns();
  } catch (err) {
    if (err.status !== 401) showSignIn(`Could not load: ${err.message}`);
    return;
  }
  $("sign-in").hidden = true; $("app").hidden = false; $("sign-out").hidden = false;
  if (!state.timer) state.timer = setInterval(poll, POLL_MS);
  await route();
}

// --- views and the address bar: #overview[&tube=ID], #segment=ID[&track=ID], #comparison=ID --

function showView(name) {
  state.view = name;
  for (const v of VIEWS) $(v).hidden = v !== name;
}

async function route() {
  const hash = new URLSearchParams(location.hash.slice(1));
  const comparison = Number(hash.get("comparison"));
  const segment = Number(hash.get("segment"));
  if (comparison) { if (comparison !== state.selected || state.view !== "detail-body") await selectComparison(comparison); return; }
  state.selected = null;
  if (segment) { await showSegment(segment, Number(hash.get("track")) || null); return; }
  await showOverview(Number(hash.get("tube")) || null);
}

// --- the landing page: every segment of a tube along its chainage -------------------------

function segmentState(s) {
  if (s.open_alarm_level) return s.open_alarm_level;
  if (!s.latest_comparison) return "none";
  if (s.growing_tracks || s.new_tracks) return "growing";
  if (s.open_tracks) return "open";
  return "ok";
}

async function showOverview(tubeId) {
  showView("overview");
  const select = $("overview-tube");
  if (!state.tubes.length) { $("overview-summary").textContent = "No tubes yet."; return; }
  const id = tubeId || Number(select.value) || state.tubes[0].id;
  if (select.options.length !== state.tubes.length) {
    select.replaceChildren(...state.tubes.map((t) => make("option", { value: t.id }, t.name)));
  }
  select.value = String(id);
  const o = await api(`/tubes/${id}/overview`);
  if (state.view !== "overview") return;
  const segs = o.segments;
  $("overview-summary").textContent =
    `${o.tube.name}: ${segs.length} segments` +
    (o.chainage_start_m !== null ? `, chainage ${o.chainage_start_m.toFixed(1)} to ${o.chainage_end_m.toFixed(1)} m` : "") +
    `, ${o.open_alarms} open alarm${o.open_alarms === 1 ? "" : "s"}`;
  TubePlots.chainageStrip($("overview-strip"), {
    segments: segs.map((s) => ({
      id: s.segment.id, name: s.segment.name, start: s.segment.chainage_start_m, end: s.segment.chainage_end_m,
      state: segmentState(s), trend: s.trend,
      short: s.latest_comparison ? `${s.open_tracks} open` : "no runs",
      label: `${s.open_tracks} open anomalies, last run ${day(s.last_run && s.last_run.measured_at)}`,
    })),
    onPick: (sid) => { location.hash = `segment=${sid}`; },
  });
  const body = $("overview-table").querySelector("tbody");
  body.replaceChildren(...segs.map((s) => {
    const tr = make("tr", { "data-segment-id": s.segment.id, class: `state-${segmentState(s)}` });
    const link = make("a", { href: `#segment=${s.segment.id}` }, s.segment.name);
    const name = make("td"); name.appendChild(link);
    const c = s.latest_comparison;
    const last = make("td");
    if (c) { const a = make("a", { href: `#comparison=${c.id}` }, `#${c.id} ${c.status}, ${c.anomaly_count} anomalies`); last.appendChild(a); }
    else last.textContent = "-";
    tr.append(
      name,
      make("td", { class: "num" }, `${s.segment.chainage_start_m.toFixed(1)} - ${s.segment.chainage_end_m.toFixed(1)}`),
      make("td", {}, s.last_run ? when(s.last_run.measured_at) : "never"),
      last,
      make("td", { class: "num" }, `${s.open_tracks}` + (s.growing_tracks ? ` (${s.growing_tracks} growing)` : "") + (s.new_tracks ? ` (${s.new_tracks} new)` : "")),
      make("td", { class: s.open_alarm_level ? `sev-${s.open_alarm_level}` : "" }, s.open_alarm_level || "none"),
      make("td", { class: "num" }, s.anomaly_counts.join(" \u2192 ") || "-"),
      make("td", { class: "trend" }, s.trend),
    );
    return tr;
  }));
}

// --- one segment: its objects run to run, its geometry over time, its references ----------

async function showSegment(id, trackId) {
  showView("segment-view");
  state.segment = id;
  const [seg, tracks, geometry, refs] = await Promise.all([
    api(`/segments/${id}`), api(`/segments/${id}/tracks?limit=200`),
    api(`/segments/${id}/geometry-history`), api(`/segments/${id}/reference-history`),
  ]);
  if (state.view !== "segment-view" || state.segment !== id) return;
  $("segment-title").textContent = `Segment ${seg.name}`;
  $("segment-subtitle").textContent =
    `chainage ${seg.chainage_start_m.toFixed(1)} to ${seg.chainage_end_m.toFixed(1)} m, ` +
    `${seg.scan_count} scans, reference scan ${seg.reference_scan_id ?? "-"}`;
  const body = $("tracks").querySelector("tbody");
  body.replaceChildren(...tracks.data.map((t) => {
    const tr = make("tr", { "data-track-id": t.id, class: `track ${t.status}` });
    const link = make("a", { href: `#segment=${id}&track=${t.id}` }, `object ${t.id}`);
    const first = make("td"); first.appendChild(link);
    const status = make("td");
    status.appendChild(make("span", { class: `badge track-status ${t.status}` }, t.status));
    if (t.status === "open" && t.latest_state) status.appendChild(make("span", { class: `badge track-state ${t.latest_state}` }, t.latest_state));
    tr.append(first, make("td", {}, t.kind), make("td", { class: "num" }, t.chainage_m.toFixed(3)), status,
      make("td", { class: "num" }, String(t.occurrences)), make("td", {}, day(t.first_seen_at)),
      make("td", {}, day(t.last_seen_at)), make("td", { class: "num" }, (1000 * t.max_deviation_m).toFixed(1)));
    return tr;
  }));
  $("tracks-empty").hidden = tracks.data.length > 0;
  showGeometry(geometry.data);
  const rb = $("references").querySelector("tbody");
  rb.replaceChildren(...refs.data.map((r) => {
    const tr = make("tr", { "data-change-id": r.id });
    tr.append(make("td", {}, when(r.changed_at)), make("td", {}, r.scan_id ?? "-"),
      make("td", {}, r.comparison_id ? `#${r.comparison_id}` : "-"), make("td", {}, r.previous_scan_id ?? "-"),
      make("td", {}, r.changed_by || "-"), make("td", { class: "reason" }, r.reason || "-"));
    return tr;
  }));
  if (trackId) await showTrack(trackId);
  else $("track-detail").hidden = true;
}

async function showTrack(id) {
  const t = await api(`/tracks/${id}`);
  $("track-detail").hidden = false;
  $("track-title").textContent = `Object ${t.id}: ${t.kind} at ${t.chainage_m.toFixed(3)} m, ${t.status}`;
  const xs = t.timeline.map((e) => (e.measured_at ? Date.parse(e.measured_at) / 86400000 : null));
  TubePlots.linePlot($("track-plot"), {
    xs,
    series: [
      { ys: t.timeline.map((e) => (e.anomaly ? 1000 * e.anomaly.max_deviation_m : null)), cls: "s-cmp", label: "max |deviation| [mm]", dots: true },
      { ys: t.timeline.map((e) => (e.anomaly ? 100 * Math.max(...e.anomaly.bbox_max.map((v, i) => v - e.anomaly.bbox_min[i])) : null)), cls: "s-ref", label: "size, largest extent [cm]", dots: true },
    ],
    xFormat: dayTick, xLabel: "run date (UTC)", yLabel: "mm / cm", yMin: 0, width: 760,
  });
  $("track-timeline").replaceChildren(...t.timeline.map((e) => {
    const li = make("li", { class: `event ${e.state}`, "data-state": e.state });
    li.appendChild(make("span", { class: `badge track-state ${e.state}` }, e.state));
    let text = ` ${when(e.measured_at)}`;
    if (e.anomaly) text += `: comparison #${e.comparison_id}, ${e.anomaly.kind}, max ${(1000 * e.anomaly.max_deviation_m).toFixed(1)} mm, ${e.anomaly.n_points} points`;
    else if (e.state === "gone") text += `: comparison #${e.comparison_id} no longer shows it`;
    else if (e.state === "accepted") text += ": a new reference holds it (re-baselined)";
    li.appendChild(document.createTextNode(text));
    if (e.comparison_id) {
      const a = make("a", { href: `#comparison=${e.comparison_id}` }, " open");
      li.appendChild(a);
    }
    return li;
  }));
  document.querySelectorAll("#tracks tr").forEach((tr) => tr.classList.toggle("selected", Number(tr.dataset.trackId) === id));
}

function showGeometry(points) {
  const xs = points.map((p) => (p.measured_at ? Date.parse(p.measured_at) / 86400000 : null));
  const circular = points.some((p) => p.diameter_m !== null);
  const rectangular = points.some((p) => p.width_m !== null || p.height_m !== null);
  const series = [];
  if (circular) series.push({ ys: points.map((p) => (p.diameter_m === null ? null : 1000 * p.diameter_m)), cls: "s-line", label: "diameter [mm]", dots: true });
  if (rectangular) {
    series.push({ ys: points.map((p) => (p.width_m === null ? null : 1000 * p.width_m)), cls: "s-line", label: "width [mm]", dots: true });
    series.push({ ys: points.map((p) => (p.height_m === null ? null : 1000 * p.height_m)), cls: "s-line2", label: "height [mm]", dots: true });
  }
  TubePlots.linePlot($("geometry-plot"), {
    xs, series, xFormat: dayTick,
    xLabel: "run date (UTC)", yLabel: circular ? "diameter [mm]" : "size [mm]",
    empty: points.length ? "no diameter, width or height measured yet" : "no finished comparison yet",
  });
  TubePlots.linePlot($("geometry-gradient-plot"), {
    xs,
    series: [{ ys: points.map((p) => p.gradient_percent), cls: "s-line", label: "mean gradient [%]", dots: true }],
    xFormat: dayTick, xLabel: "run date (UTC)", yLabel: "gradient [%]",
    empty: "no gradient measured yet",
  });
  const last = points[points.length - 1];
  const parts = [];
  if (last) {
    parts.push(`${last.section || "unknown"} section`);
    if (last.ovality !== null) parts.push(`ovality ${(100 * last.ovality).toFixed(2)} %`);
    if (last.gradient_percent !== null) parts.push(`gradient ${last.gradient_percent.toFixed(3)} %`);
    if (last.min_clearance_m !== null) parts.push(`minimum envelope clearance ${mm(last.min_clearance_m)}`);
    parts.push(`${points.length} measurements (reference and runs)`);
  }
  $("geometry-summary").textContent = parts.join(", ");
}

// --- tubes, segments, comparisons -----------------------------------------------------

async function loadTree() {
  const tubes = await api("/tubes?limit=100");
  state.tubes = tubes.data;
  const body = $("tree-body");
  const parts = [];
  for (const tube of tubes.data) {
    const details = make("details", { class: "tree-tube", open: true, "data-tube-id": tube.id });
    details.appendChild(make("summary", {}, tube.name));
    const segments = await api(`/tubes/${tube.id}/segments?limit=100`);
    if (!segments.data.length) details.appendChild(make("p", { class: "muted" }, "no segments"));
    for (const seg of segments.data) {
      const sd = make("details", { class: "tree-segment", open: true, "data-segment-id": seg.id });
      const summary = make("summary", {});
      summary.appendChild(make("a", { href: `#segment=${seg.id}`, class: "segment-link" },
        `${seg.name} (${seg.chainage_start_m.toFixed(1)} - ${seg.chainage_end_m.toFixed(1)} m)`));
      sd.appendChild(summary);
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
        `${r.segments_done} stored, ${r.segments_partial} partial | comparisons ${r.comparisons_queued} queued, ${r.comparisons_done} done`));
    if (r.warning) item.appendChild(make("p", { class: "warning run-warning" }, r.warning));
    for (const p of r.partial_segments || []) {
      item.appendChild(make("p", { class: "muted partial", "data-segment-id": p.segment_id }, `${p.name} left partial: ${p.reason}`));
    }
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
    if (state.view === "overview") await showOverview(Number($("overview-tube").value) || null);
  } catch (err) {
    if (err.status !== 401) console.warn("poll failed", err);
  }
}

// --- one comparison --------------------------------------------------------------------

async function selectComparison(id) {
  state.selected = id;
  state.detailStatus = null;
  showView("detail-body");
  if (location.hash !== `#comparison=${id}`) history.replaceState(null, "", `#comparison=${id}`);
  $("rebaseline-result").textContent = "";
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
  showView("detail-body");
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
  for (const b of ["download-pdf", "open-viewer", "download-las"]) $(b).disabled = !done;
  $("rebaseline-form").hidden = !(done && state.role === "admin");
  if (!full && (wasFinished || !done)) return;
  showRegistration(c);
  await showAnomalies(c);
  if (done) {
    const failed = (plot) => (err) => {
      if (err.status === 401) return;
      $(plot).replaceChildren(make("p", { class: "muted" }, `Not available: ${err.message}`));
    };
    await Promise.all([showDeviation(c).catch(failed("deviation-plot")), showTube(c).catch(failed("diameter-plot"))]);
  }
  else for (const p of ["deviation-plot", "changed-plot", "context-plot", "diameter-plot", "gradient-plot"]) $(p).replaceChildren();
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
  const since = make("td", { class: "track-cell" });
  if (a.track_id) {
    const link = make("a", { href: `#segment=${a.segment_id}&track=${a.track_id}` }, a.track_state || "tracked");
    link.className = `badge track-state ${a.track_state || ""}`;
    since.appendChild(link);
  } else since.textContent = "-";
  tr.appendChild(since);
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
  const markers = (state.anomalies || []).map((a) => ({ x: a.chainage_m, label: `#${a.index}` }));
  $("deviation-note").textContent = p.decision ? "" :
    "This comparison was stored before the decision's measures were kept; request it again to see them. Shown instead: all points' deviation.";
  if (p.decision) {
    TubePlots.linePlot($("deviation-plot"), {
      xs: p.chainage_m,
      bands: [{ lo: p.lod_median_mm, hi: p.lod_p95_mm, cls: "band", label: "tolerance held to (median to 95th pct.)" }],
      series: [
        { ys: p.comparison_changed_max_mm, cls: "s-cmp", label: "changed: appeared / moved in", dots: true },
        { ys: p.reference_changed_max_mm, cls: "s-ref", label: "changed: missing / moved out", dots: true },
      ],
      hlines: [{ y: p.threshold_mm, cls: "thr", label: `threshold ${p.threshold_mm.toFixed(0)} mm` }],
      markers, xLabel: "chainage [m]", yLabel: "|deviation| [mm]", yMin: 0,
    });
    TubePlots.linePlot($("changed-plot"), {
      xs: p.chainage_m, series: [],
      bars: [
        { ys: p.anomaly_points_per_m, cls: "bar-anom", label: "changed points in an anomaly" },
        { ys: p.other_changed_per_m, cls: "bar-other", label: "changed, in no anomaly (too small or unconfirmed)" },
      ],
      markers, xLabel: "chainage [m]", yLabel: "points per metre", yMin: 0,
    });
  } else {
    $("changed-plot").replaceChildren();
  }
  TubePlots.linePlot(p.decision ? $("context-plot") : $("deviation-plot"), {
    xs: p.chainage_m,
    series: [
      { ys: p.comparison_max_mm, cls: p.decision ? "s-cmp-faint" : "s-cmp", label: "comparison, max of all points" },
      { ys: p.reference_max_mm, cls: p.decision ? "s-ref-faint" : "s-ref", label: "reference, max of all points" },
      { ys: p.comparison_p95_mm, cls: "s-p95", label: "comparison, 95th percentile" },
    ],
    hlines: [{ y: p.threshold_mm, cls: "thr", label: `threshold ${p.threshold_mm.toFixed(0)} mm` }],
    markers, xLabel: "chainage [m]", yLabel: "|deviation| [mm]", yMin: 0,
  });
}

async function showTube(c) {
  let t;
  try { t = await api(`/comparisons/${c.id}/tube-profile`); } catch (err) {
    $("tube-summary").textContent = `No tube profile: ${err.message}`; return;
  }
  const toMm = (a) => (a || []).map((v) => (v === null ? null : 1000 * v));
  const section = t.section || "circular";
  const s = t.summary || {};
  if (section === "rectangular") {
    $("section-title").textContent = "Tube cross-section: rectangular (width and height)";
    const series = [{ ys: toMm(t.width_m), cls: "s-line", label: "width [mm]" }];
    if ((t.height_m || []).some((v) => v !== null)) series.push({ ys: toMm(t.height_m), cls: "s-line2", label: "height [mm]" });
    TubePlots.linePlot($("diameter-plot"), { xs: t.chainage_m, series, width: 460, xLabel: "chainage [m]", yLabel: "size [mm]" });
  } else if (section === "circular") {
    $("section-title").textContent = "Tube cross-section: circular (diameter)";
    TubePlots.linePlot($("diameter-plot"), {
      xs: t.chainage_m, series: [{ ys: toMm(t.diameter_m), cls: "s-line", label: "circle-fit diameter [mm]" }],
      width: 460, xLabel: "chainage [m]", yLabel: "diameter [mm]",
    });
  } else {
    $("section-title").textContent = "Tube cross-section: neither round nor a box (no size measures)";
    $("diameter-plot").replaceChildren(make("p", { class: "muted" }, "The section is neither circular nor rectangular; no diameter or width is reported."));
  }
  TubePlots.linePlot($("gradient-plot"), {
    xs: t.chainage_m, series: [{ ys: t.gradient_percent, cls: "s-line", label: "centreline gradient [%]" }],
    hlines: [{ y: 0, cls: "grid" }], width: 460, xLabel: "chainage [m]", yLabel: "gradient [%]",
  });
  const parts = [`${section} section`];
  if (s.gradient_percent !== null && s.gradient_percent !== undefined) parts.push(`mean gradient ${s.gradient_percent.toFixed(3)} %`);
  if (section === "circular" && s.diameter_m && s.diameter_m.mean) parts.push(`diameter ${mm(s.diameter_m.min)} to ${mm(s.diameter_m.max)}`);
  if (section === "circular" && s.ovality && s.ovality.mean !== null && s.ovality.mean !== undefined) parts.push(`ovality ${(100 * s.ovality.mean).toFixed(1)} %`);
  if (section === "rectangular" && s.width_m && s.width_m.mean) parts.push(`width ${mm(s.width_m.mean)}`);
  if (section === "rectangular" && s.height_m && s.height_m.mean) parts.push(`height ${mm(s.height_m.mean)}`);
  if (s.min_clearance_m !== null && s.min_clearance_m !== undefined) parts.push(`minimum envelope clearance ${mm(s.min_clearance_m)}`);
  $("tube-summary").textContent = parts.join(", ");
}

async function rebaseline(event) {
  event.preventDefault();
  const reason = $("rebaseline-reason").value.trim();
  const c = state.comparisons.get(state.selected) || await api(`/comparisons/${state.selected}`);
  try {
    const change = await api(`/segments/${c.segment_id}/rebaseline`, {
      method: "POST", json: { comparison_id: state.selected, reason },
    });
    $("rebaseline-result").textContent =
      `Scan ${change.scan_id} is now the reference (was ${change.previous_scan_id ?? "-"}); on record as change ${change.id}.`;
    $("rebaseline-reason").value = "";
  } catch (err) {
    if (err.status !== 401) $("rebaseline-result").textContent = `Not accepted: ${err.message}`;
  }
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
  const path = kind.startsWith("export.") ? kind : `report.${kind}`;
  const response = await api(`/comparisons/${state.selected}/${path}`, { raw: true });
  const blob = await response.blob();
  const url = URL.createObjectURL(blob);
  const name = kind.startsWith("export.") ? `comparison-${state.selected}.${kind.slice(7)}` : `comparison-${state.selected}.${kind}`;
  const a = make("a", { href: url, download: name });
  document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

document.addEventListener("DOMContentLoaded", () => {
  $("sign-in-form").addEventListener("submit", signIn);
  $("sign-out").addEventListener("click", () => signOut(""));
  $("open-viewer").addEventListener("click", openViewer);
  $("download-csv").addEventListener("click", () => download("csv").catch((e) => alert(e.message)));
  $("download-pdf").addEventListener("click", () => download("pdf").catch((e) => alert(e.message)));
  $("download-las").addEventListener("click", () => download("export.las").catch((e) => alert(e.message)));
  $("rebaseline-form").addEventListener("submit", rebaseline);
  $("overview-tube").addEventListener("change", () => { location.hash = `overview&tube=${$("overview-tube").value}`; });
  window.addEventListener("hashchange", () => { if (token()) route().catch((e) => console.warn(e)); });
  if (token()) start(); else showSignIn("");
});
