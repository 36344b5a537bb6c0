// Inline-SVG plots for the dashboard: no libraries, no CDN. The page only draws what the API
// returned; null values break a line (a bin or step without data). Every plot carries its axis
// labels (with units) and a legend of what it draws.
"use strict";

const TubePlots = (() => {
  const NS = "http://www.w3.org/2000/svg";

  function el(name, attrs, text) {
    const node = document.createElementNS(NS, name);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
    if (text !== undefined) node.textContent = text;
    return node;
  }

  // Round tick values (1, 2, 5 x 10^k) covering [lo, hi], about `count` of them.
  function ticks(lo, hi, count) {
    if (!(hi > lo)) { hi = lo + 1; }
    const raw = (hi - lo) / Math.max(count, 1);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(+v.toFixed(10));
    return { values: out, step };
  }

  function fmt(v, step) {
    const digits = Math.max(0, -Math.floor(Math.log10(step)));
    return v.toFixed(Math.min(digits, 4));
  }

  const itemWidth = (item) => 30 + 6.2 * item.label.length;

  // Rows of legend items that fit between x0 and x1.
  function legendRows(items, x0, x1) {
    const rows = [[]];
    let x = x0;
    for (const item of items) {
      if (x + itemWidth(item) > x1 && rows[rows.length - 1].length) { rows.push([]); x = x0; }
      rows[rows.length - 1].push(item);
      x += itemWidth(item);
    }
    return rows;
  }

  // The legend at the top of the plot: [{label, cls, kind: line|band|bar|dash|dot}].
  function legend(svg, rows, x0, y0) {
    rows.forEach((row, r) => legendRow(svg, row, x0, y0 + 13 * r));
  }

  function legendRow(svg, items, x0, y) {
    let x = x0;
    for (const item of items) {
      const g = el("g", { class: "legend-item", "data-label": item.label });
      if (item.kind === "band" || item.kind === "bar") {
        g.appendChild(el("rect", { class: item.cls, x, y: y - 7, width: 16, height: 8 }));
      } else if (item.kind === "dot") {
        g.appendChild(el("circle", { class: item.cls, cx: x + 8, cy: y - 3, r: 3 }));
      } else {
        g.appendChild(el("line", { class: item.cls, x1: x, x2: x + 16, y1: y - 3, y2: y - 3 }));
      }
      g.appendChild(el("text", { x: x + 20, y: y + 1 }, item.label));
      svg.appendChild(g);
      x += itemWidth(item);
    }
  }

  // spec: {xs, series: [{ys, cls, label, dots}], bands: [{lo, hi, cls, label}],
  //        bars: [{ys, cls, label}] (stacked), hlines: [{y, cls, label}], markers: [{x, label}],
  //        xLabel, yLabel, yMin, width, xFormat, markerLabel}
  function linePlot(container, spec) {
    const W = spec.width || 760, L = 56, R = 14, B = 40;
    const items = [];
    for (const s of spec.series) if (s.label) items.push({ label: s.label, cls: s.cls, kind: s.dots ? "dot" : "line" });
    for (const b of spec.bands || []) if (b.label) items.push({ label: b.label, cls: b.cls, kind: "band" });
    for (const b of spec.bars || []) if (b.label) items.push({ label: b.label, cls: b.cls, kind: "bar" });
    for (const h of spec.hlines || []) if (h.label) items.push({ label: h.label, cls: h.cls, kind: "dash" });
    if ((spec.markers || []).length) items.push({ label: spec.markerLabel || "anomaly", cls: "anom", kind: "line" });
    const rows = legendRows(items, L, W - R);
    const T = 18 + 13 * rows.length, H = 220 + T;
    container.replaceChildren();
    const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": spec.yLabel || "plot" });
    const xs = spec.xs || [];
    const ys = [];
    const bars = spec.bars || [];
    const bands = spec.bands || [];
    for (const s of spec.series) s.ys.forEach((y, i) => { if (y !== null && xs[i] !== null) ys.push(y); });
    for (const b of bands) b.hi.forEach((y, i) => { if (y !== null && xs[i] !== null) ys.push(y); });
    if (bars.length) {
      xs.forEach((_, i) => ys.push(bars.reduce((sum, b) => sum + (b.ys[i] || 0), 0)));
      ys.push(0);
    }
    for (const h of spec.hlines || []) ys.push(h.y);
    const finiteXs = xs.filter((x) => x !== null);
    if (!finiteXs.length || !ys.length) {
      svg.setAttribute("viewBox", `0 0 ${W} 40`);
      svg.appendChild(el("text", { x: W / 2, y: 24, "text-anchor": "middle" }, spec.empty || "no data"));
      container.appendChild(svg);
      return svg;
    }
    let x0 = Math.min(...finiteXs), x1 = Math.max(...finiteXs);
    if (x1 === x0) { x0 -= 0.5; x1 += 0.5; }
    let y0 = spec.yMin !== undefined ? Math.min(spec.yMin, ...ys) : Math.min(...ys);
    let y1 = Math.max(...ys);
    if (y1 === y0) { y0 -= 0.5; y1 += 0.5; }
    const pad = (y1 - y0) * 0.06; y1 += pad; if (spec.yMin === undefined) y0 -= pad;
    const px = (x) => L + ((x - x0) / (x1 - x0)) * (W - L - R);
    const py = (y) => T + (1 - (y - y0) / (y1 - y0)) * (H - T - B);

    const xt = ticks(x0, x1, W > 600 ? 10 : 6), yt = ticks(y0, y1, 5);
    const xf = spec.xFormat ? (v) => spec.xFormat(v, xt.step) : (v) => fmt(v, xt.step);
    for (const v of yt.values) {
      svg.appendChild(el("line", { class: "grid", x1: L, x2: W - R, y1: py(v), y2: py(v) }));
      svg.appendChild(el("text", { x: L - 6, y: py(v) + 4, "text-anchor": "end" }, fmt(v, yt.step)));
    }
    for (const v of xt.values) {
      svg.appendChild(el("line", { class: "axis", x1: px(v), x2: px(v), y1: H - B, y2: H - B + 4 }));
      svg.appendChild(el("text", { x: px(v), y: H - B + 16, "text-anchor": "middle" }, xf(v)));
    }
    svg.appendChild(el("line", { class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B }));
    svg.appendChild(el("line", { class: "axis", x1: L, x2: L, y1: T, y2: H - B }));
    if (spec.xLabel) svg.appendChild(el("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle" }, spec.xLabel));
    if (spec.yLabel) {
      svg.appendChild(el("text", { x: 12, y: (T + H - B) / 2, "text-anchor": "middle",
        transform: `rotate(-90 12 ${(T + H - B) / 2})` }, spec.yLabel));
    }
    for (const b of bands) {  // a filled band between lo and hi, broken where either is null
      let run = [];
      const flush = () => {
        if (run.length > 1) {
          const top = run.map((i) => `${px(xs[i]).toFixed(1)},${py(b.hi[i]).toFixed(1)}`);
          const bottom = run.slice().reverse().map((i) => `${px(xs[i]).toFixed(1)},${py(b.lo[i]).toFixed(1)}`);
          svg.appendChild(el("polygon", { class: b.cls, points: top.concat(bottom).join(" ") }));
        }
        run = [];
      };
      xs.forEach((x, i) => { if (x === null || b.lo[i] === null || b.hi[i] === null) flush(); else run.push(i); });
      flush();
    }
    if (bars.length) {
      const step = finiteXs.length > 1 ? (x1 - x0) / (finiteXs.length - 1) : 1;
      const w = Math.max(1, (px(x0 + step) - px(x0)) * 0.9);
      xs.forEach((x, i) => {
        if (x === null) return;
        let base = 0;
        for (const b of bars) {
          const v = b.ys[i] || 0;
          if (v > 0) {
            svg.appendChild(el("rect", { class: b.cls, x: px(x) - w / 2, y: py(base + v), width: w,
              height: Math.max(0.5, py(base) - py(base + v)) }));
          }
          base += v;
        }
      });
    }
    for (const s of spec.series) {
      let d = "", pen = false;
      s.ys.forEach((y, i) => {
        if (y === null || xs[i] === null) { pen = false; return; }
        d += `${pen ? "L" : "M"}${px(xs[i]).toFixed(1)},${py(y).toFixed(1)}`;
        pen = true;
        if (s.dots) svg.appendChild(el("circle", { class: `${s.cls} dot`, cx: px(xs[i]), cy: py(y), r: 3 }));
      });
      svg.appendChild(el("path", { class: s.cls, d }));
    }
    for (const h of spec.hlines || []) {
      svg.appendChild(el("line", { class: h.cls, x1: L, x2: W - R, y1: py(h.y), y2: py(h.y) }));
    }
    for (const m of spec.markers || []) {
      if (m.x < x0 || m.x > x1) continue;
      svg.appendChild(el("line", { class: "anom", x1: px(m.x), x2: px(m.x), y1: T, y2: H - B }));
      svg.appendChild(el("text", { class: "anom marker", x: px(m.x) + 3, y: T + 10 }, m.label));
    }
    legend(svg, rows, L, 14);
    container.appendChild(svg);
    return svg;
  }

  // The tube along chainage, one box per segment, coloured by its state; a click calls onPick.
  // segments: [{id, name, start, end, state, trend, label}], states as the CSS classes chip.*
  function chainageStrip(container, spec) {
    const W = 1000, H = 120, L = 20, R = 20, T = 16, BAR = 44;
    container.replaceChildren();
    const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": "segments along chainage" });
    const segs = spec.segments;
    if (!segs.length) {
      svg.appendChild(el("text", { x: W / 2, y: H / 2, "text-anchor": "middle" }, "This tube has no segments yet."));
      container.appendChild(svg);
      return svg;
    }
    const x0 = Math.min(...segs.map((s) => s.start)), x1 = Math.max(...segs.map((s) => s.end));
    const px = (x) => L + ((x - x0) / Math.max(x1 - x0, 1e-9)) * (W - L - R);
    for (const s of segs) {
      const g = el("g", { class: `segment ${s.state}`, "data-segment-id": s.id, tabindex: 0, role: "button",
        "aria-label": `${s.name}: ${s.label}` });
      const x = px(s.start), w = Math.max(2, px(s.end) - px(s.start) - 2);
      g.appendChild(el("rect", { class: `chip ${s.state}`, x: x + 1, y: T, width: w, height: BAR, rx: 3 }));
      const arrow = { rising: "\u2191", falling: "\u2193", steady: "\u2192", none: "" }[s.trend] || "";
      if (w >= 7 * Math.max(s.name.length, s.short.length + 2)) {  // else the tooltip says it
        g.appendChild(el("text", { x: x + w / 2, y: T + 18, "text-anchor": "middle", class: "seg-name" }, s.name));
        g.appendChild(el("text", { x: x + w / 2, y: T + 34, "text-anchor": "middle" }, `${s.short} ${arrow}`.trim()));
      }
      g.appendChild(el("title", {}, `${s.name}: ${s.label}`));
      g.addEventListener("click", () => spec.onPick(s.id));
      g.addEventListener("keydown", (e) => { if (e.key === "Enter") spec.onPick(s.id); });
      svg.appendChild(g);
    }
    const xt = ticks(x0, x1, 8);
    const y = T + BAR + 8;
    svg.appendChild(el("line", { class: "axis", x1: L, x2: W - R, y1: y, y2: y }));
    for (const v of xt.values) {
      svg.appendChild(el("line", { class: "axis", x1: px(v), x2: px(v), y1: y, y2: y + 4 }));
      svg.appendChild(el("text", { x: px(v), y: y + 16, "text-anchor": "middle" }, fmt(v, xt.step)));
    }
    svg.appendChild(el("text", { x: (L + W - R) / 2, y: H - 4, "text-anchor": "middle" }, "chainage [m]"));
    container.appendChild(svg);
    return svg;
  }

  return { linePlot, chainageStrip };
})();
