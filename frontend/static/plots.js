// Inline-SVG line plots for the dashboard: no libraries, no CDN. The page only draws what the
// API returned; null values break a line (a bin or step without data).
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

  // spec: {xs, series: [{ys, cls}], hlines: [{y, cls, label}], markers: [{x, label}],
  //        xLabel, yLabel, yMin, width}
  function linePlot(container, spec) {
    const W = spec.width || 760, H = 230, L = 56, R = 14, T = 12, B = 40;
    container.replaceChildren();
    const svg = el("svg", { viewBox: `0 0 ${W} ${H}`, role: "img", "aria-label": spec.yLabel || "plot" });
    const xs = spec.xs || [];
    const ys = [];
    for (const s of spec.series) s.ys.forEach((y, i) => { if (y !== null && xs[i] !== null) ys.push(y); });
    for (const h of spec.hlines || []) ys.push(h.y);
    const finiteXs = xs.filter((x) => x !== null);
    if (!finiteXs.length || !ys.length) {
      svg.appendChild(el("text", { x: W / 2, y: H / 2, "text-anchor": "middle" }, "no data"));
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
    for (const v of yt.values) {
      svg.appendChild(el("line", { class: "grid", x1: L, x2: W - R, y1: py(v), y2: py(v) }));
      svg.appendChild(el("text", { x: L - 6, y: py(v) + 4, "text-anchor": "end" }, fmt(v, yt.step)));
    }
    for (const v of xt.values) {
      svg.appendChild(el("line", { class: "axis", x1: px(v), x2: px(v), y1: H - B, y2: H - B + 4 }));
      svg.appendChild(el("text", { x: px(v), y: H - B + 16, "text-anchor": "middle" }, fmt(v, xt.step)));
    }
    svg.appendChild(el("line", { class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B }));
    svg.appendChild(el("line", { class: "axis", x1: L, x2: L, y1: T, y2: H - B }));
    if (spec.xLabel) svg.appendChild(el("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle" }, spec.xLabel));
    if (spec.yLabel) {
      svg.appendChild(el("text", { x: 12, y: (T + H - B) / 2, "text-anchor": "middle",
        transform: `rotate(-90 12 ${(T + H - B) / 2})` }, spec.yLabel));
    }
    for (const s of spec.series) {
      let d = "", pen = false;
      s.ys.forEach((y, i) => {
        if (y === null || xs[i] === null) { pen = false; return; }
        d += `${pen ? "L" : "M"}${px(xs[i]).toFixed(1)},${py(y).toFixed(1)}`;
        pen = true;
      });
      svg.appendChild(el("path", { class: s.cls, d }));
    }
    for (const h of spec.hlines || []) {
      svg.appendChild(el("line", { class: h.cls, x1: L, x2: W - R, y1: py(h.y), y2: py(h.y) }));
      if (h.label) svg.appendChild(el("text", { x: W - R - 4, y: py(h.y) - 4, "text-anchor": "end", class: "anom" }, h.label));
    }
    for (const m of spec.markers || []) {
      if (m.x < x0 || m.x > x1) continue;
      svg.appendChild(el("line", { class: "anom", x1: px(m.x), x2: px(m.x), y1: T, y2: H - B }));
      svg.appendChild(el("text", { class: "anom marker", x: px(m.x) + 3, y: T + 10 }, m.label));
    }
    container.appendChild(svg);
    return svg;
  }

  return { linePlot };
})();
