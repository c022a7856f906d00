// Small SVG figures for the bake page's report; each returns an <svg> element sized by its viewBox.

const NS = "http://www.w3.org/2000/svg";
export const STAGE_COLOURS = { prepare: "#8e6cd1", cache_seed: "#7a9cc9", cache: "#5b8fd0", irradiance: "#2f6fdb",
                                depth: "#1f8a4c", assemble: "#f0a03c" };

function svg(width, height, cls) {
  const s = document.createElementNS(NS, "svg");
  s.setAttribute("viewBox", `0 0 ${width} ${height}`);
  s.setAttribute("width", "100%");
  if (cls) s.setAttribute("class", cls);
  return s;
}

function node(parent, tag, attrs = {}, text) {
  const e = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  parent.append(e);
  return e;
}

export function formatSeconds(s) {
  if (!Number.isFinite(s)) return "—";
  if (s < 1) return `${(s * 1000).toFixed(0)} ms`;
  if (s < 60) return `${s.toFixed(1)} s`;
  const m = Math.floor(s / 60);
  return m < 60 ? `${m} min ${Math.round(s - 60 * m)} s` : `${Math.floor(m / 60)} h ${m % 60} min`;
}

export function formatCount(n) {
  if (n >= 1e9) return `${(n / 1e9).toFixed(2)} G`;
  if (n >= 1e6) return `${(n / 1e6).toFixed(2)} M`;
  if (n >= 1e4) return `${(n / 1e3).toFixed(1)} k`;
  return String(n);
}

/** Horizontal bars: items = [{label, value, colour?}], each with its count written beside it. */
export function barList(items) {
  const row = 22, width = 300, labelWidth = 78;
  const max = Math.max(1, ...items.map((i) => i.value));
  const s = svg(width, row * items.length + 4, "bars");
  items.forEach((item, k) => {
    const y = 2 + k * row;
    const g = node(s, "g", { "data-flag": item.label });
    node(g, "text", { x: 0, y: y + 14, class: "label" }, item.label);
    const w = ((width - labelWidth - 60) * item.value) / max;
    node(g, "rect", { x: labelWidth, y: y + 3, width: Math.max(w, item.value > 0 ? 1 : 0), height: 14, rx: 2,
                      fill: item.colour || "#2f6fdb" });
    node(g, "text", { x: labelWidth + w + 6, y: y + 14, class: "value" }, String(item.value));
  });
  return s;
}

/** A histogram of `values` (a typed array) over [0, max] in `bins` bins; markers = [{value, label}]. */
export function histogram(values, { bins = 24, markers = [], format = (v) => v } = {}) {
  const width = 300, height = 150, left = 30, bottom = 22, top = 8;
  const finite = Array.from(values).filter(Number.isFinite);
  const max = finite.length ? Math.max(...finite) : 1;
  const hi = max > 0 ? max * (1 + 1e-9) : 1;
  const counts = new Array(bins).fill(0);
  for (const v of finite) counts[Math.min(bins - 1, Math.floor((v / hi) * bins))] += 1;
  const peak = Math.max(1, ...counts);
  const s = svg(width, height, "histogram");
  s.dataset.counts = counts.join(",");
  s.dataset.max = String(hi);
  const plotW = width - left - 4, plotH = height - top - bottom;
  node(s, "line", { x1: left, y1: top + plotH, x2: left + plotW, y2: top + plotH, class: "axis" });
  counts.forEach((c, k) => {
    const h = (plotH * c) / peak;
    node(s, "rect", { x: left + (k * plotW) / bins + 0.5, y: top + plotH - h, width: plotW / bins - 1, height: h,
                      class: "hist" }).append(Object.assign(document.createElementNS(NS, "title"),
      { textContent: `${format((k * hi) / bins)} – ${format(((k + 1) * hi) / bins)}: ${c} probes` }));
  });
  node(s, "text", { x: left - 4, y: top + 8, "text-anchor": "end" }, String(peak));
  node(s, "text", { x: left - 4, y: top + plotH, "text-anchor": "end" }, "0");
  node(s, "text", { x: left, y: height - 6 }, format(0));
  node(s, "text", { x: left + plotW, y: height - 6, "text-anchor": "end" }, format(hi));
  for (const m of markers) {
    if (!Number.isFinite(m.value)) continue;
    const x = left + (plotW * m.value) / hi;
    node(s, "line", { x1: x, y1: top, x2: x, y2: top + plotH, class: "marker" });
    node(s, "text", { x: x + 3, y: top + 10 + 12 * markers.indexOf(m), class: "label" }, m.label);
  }
  return s;
}

/** One stacked bar of wall time per stage, with a legend. */
export function stageTimes(stageSeconds) {
  const width = 300, height = 70;
  const entries = Object.entries(stageSeconds).filter(([, v]) => Number.isFinite(v));
  const total = entries.reduce((a, [, v]) => a + v, 0) || 1;
  const s = svg(width, height, "stage-times");
  let x = 0;
  for (const [name, seconds] of entries) {
    const w = (width * seconds) / total;
    node(s, "rect", { x, y: 4, width: Math.max(w, 0), height: 18, fill: STAGE_COLOURS[name] || "#888", "data-stage": name })
      .append(Object.assign(document.createElementNS(NS, "title"), { textContent: `${name}: ${formatSeconds(seconds)}` }));
    x += w;
  }
  entries.forEach(([name, seconds], k) => {
    const lx = (k % 2) * 150, ly = 40 + Math.floor(k / 2) * 16;
    node(s, "rect", { x: lx, y: ly - 9, width: 10, height: 10, fill: STAGE_COLOURS[name] || "#888" });
    node(s, "text", { x: lx + 14, y: ly, class: "label" }, `${name} ${formatSeconds(seconds)}`);
  });
  return s;
}

/**
 * The presets' measured error against rays per probe (log-log), the bake's preset ringed, and the bake's
 * own median error estimate at its ray count.
 */
export function presetFigure(presets, { current = null, rays = null, estimate = null } = {}) {
  const width = 300, height = 170, left = 40, right = 16, top = 10, bottom = 30;
  const xs = presets.map((p) => p.rays_per_probe).concat(rays ? [rays] : []);
  const ys = presets.map((p) => p.error).concat(estimate > 0 ? [estimate] : []);
  const x0 = Math.log10(Math.min(...xs) / 2), x1 = Math.log10(Math.max(...xs) * 2);
  const y0 = Math.log10(Math.min(...ys) / 2), y1 = Math.log10(Math.max(...ys) * 2);
  const X = (v) => left + ((Math.log10(v) - x0) / (x1 - x0)) * (width - left - right);
  const Y = (v) => top + (1 - (Math.log10(v) - y0) / (y1 - y0)) * (height - top - bottom);
  const s = svg(width, height, "preset-figure");
  node(s, "line", { x1: left, y1: height - bottom, x2: width - right, y2: height - bottom, class: "axis" });
  node(s, "line", { x1: left, y1: top, x2: left, y2: height - bottom, class: "axis" });
  node(s, "text", { x: (left + width) / 2, y: height - 4, "text-anchor": "middle" }, "rays per probe");
  node(s, "text", { x: 4, y: top + 8 }, "error");
  // the path tracer's presets are one curve; a preset on another estimator is a point beside it
  const curve = presets.filter((p) => !p.estimator);
  node(s, "polyline", { points: curve.map((p) => `${X(p.rays_per_probe)},${Y(p.error)}`).join(" "), class: "curve" });
  for (const p of presets) {
    const cls = p.name === current ? "point current" : "point";
    const g = node(s, "g", { "data-preset": p.name, class: p.name === current ? "current" : "" });
    node(g, "circle", { cx: X(p.rays_per_probe), cy: Y(p.error), r: p.name === current ? 6 : 4, class: cls });
    const last = p === curve[curve.length - 1];
    // a preset off the curve is labelled below its point, clear of the curve's labels above theirs
    node(g, "text", { x: X(p.rays_per_probe) + (last ? -7 : p.estimator ? 0 : 7), y: Y(p.error) + (p.estimator ? 14 : -6),
                      class: "label", "text-anchor": last ? "end" : p.estimator ? "middle" : "start" },
         `${p.name} ${(100 * p.error).toFixed(1)}%`);
    node(s, "text", { x: X(p.rays_per_probe), y: height - bottom + 12, "text-anchor": "middle" }, formatCount(p.rays_per_probe));
  }
  if (rays && estimate > 0) {
    const g = node(s, "g", { class: "bake-estimate" });
    node(g, "rect", { x: X(rays) - 5, y: Y(estimate) - 5, width: 10, height: 10, class: "estimate" });
    node(g, "title", {}, `this bake: median probe_error ${(100 * estimate).toFixed(2)}% at ${rays} rays`);
  }
  return s;
}
