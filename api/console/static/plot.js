/* Small SVG plots on a shared time axis (no library). Long series are reduced to a min and a
 * max per pixel column, so a 27,000-step episode draws about as fast as a short one and no
 * spike disappears. Every chart keeps the same left/right margins so their x axes line up. */
"use strict";

const Plot = (() => {
  const { svg, el } = HA;
  const M = { left: 58, right: 12, top: 8, bottom: 20 };

  function niceTicks(lo, hi, count) {
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [];
    if (hi === lo) return [lo];
    const raw = (hi - lo) / Math.max(1, count);
    const mag = 10 ** Math.floor(Math.log10(raw));
    const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    return out;
  }
  function tickLabel(v) {
    const a = Math.abs(v);
    if (a >= 1e6) return `${+(v / 1e6).toFixed(2)}M`;
    if (a >= 1e4) return `${+(v / 1e3).toFixed(1)}k`;
    return String(+v.toFixed(a < 1 && a > 0 ? 3 : 2));
  }

  /* Reduce (x, y) to at most two points per bucket (min, max, in order). xs are increasing. */
  function reduce(xs, ys, x0, x1, buckets) {
    const n = ys.length;
    if (n <= buckets * 2) {
      const out = [];
      for (let i = 0; i < n; i++) if (ys[i] !== null && Number.isFinite(ys[i])) out.push([xs ? xs[i] : i, ys[i]]);
      return out;
    }
    const out = [];
    const span = (x1 - x0) || 1;
    let b = -1, lo = null, hi = null;
    const flush = () => {
      if (lo === null) return;
      if (lo[0] <= hi[0]) { out.push(lo); if (hi !== lo) out.push(hi); } else { out.push(hi); out.push(lo); }
    };
    for (let i = 0; i < n; i++) {
      const x = xs ? xs[i] : i, y = ys[i];
      if (y === null || !Number.isFinite(y)) continue;
      const bi = Math.floor(((x - x0) / span) * buckets);
      if (bi !== b) { flush(); b = bi; lo = hi = [x, y]; continue; }
      if (y < lo[1]) lo = [x, y];
      if (y > hi[1]) hi = [x, y];
    }
    flush();
    return out;
  }

  class Chart {
    /* opts: {title, height, xDomain: [x0, x1], onPick(x), kind: "lines" | "bands" | "raster"} */
    constructor(container, opts) {
      this.opts = opts;
      this.cursorX = null;
      this.root = el("figure", { class: "chart", dataset: { chart: opts.id || opts.title } },
        el("figcaption", { text: opts.title }));
      this.legend = el("span", { class: "legend" });
      this.root.firstChild.append(this.legend);
      container.append(this.root);
      this.width = 0;
    }
    x(v) {
      const [x0, x1] = this.opts.xDomain;
      return M.left + ((v - x0) / ((x1 - x0) || 1)) * (this.width - M.left - M.right);
    }
    invX(px) {
      const [x0, x1] = this.opts.xDomain;
      const t = (px - M.left) / Math.max(1, this.width - M.left - M.right);
      return x0 + Math.min(1, Math.max(0, t)) * (x1 - x0);
    }
    frame(height) {
      this.width = Math.max(240, Math.floor(this.root.clientWidth || 600));
      const s = svg("svg", { width: this.width, height, viewBox: `0 0 ${this.width} ${height}`, class: "plot" });
      this.svgEl = s;
      this.height = height;
      const [x0, x1] = this.opts.xDomain;
      const axis = svg("g", { class: "axis" });
      for (const t of niceTicks(x0, x1, Math.max(2, Math.floor(this.width / 110)))) {
        const px = this.x(t);
        axis.append(svg("line", { x1: px, x2: px, y1: M.top, y2: height - M.bottom, class: "grid" }),
          svg("text", { x: px, y: height - 5, "text-anchor": "middle", text: tickLabel(t) }));
      }
      s.append(axis);
      this.cursor = svg("line", { class: "cursor", y1: M.top, y2: height - M.bottom, x1: -10, x2: -10 });
      if (this.opts.onPick) {
        const pick = (ev) => {
          const r = s.getBoundingClientRect();
          this.opts.onPick(this.invX(((ev.clientX - r.left) / r.width) * this.width));
        };
        s.addEventListener("pointerdown", (ev) => {
          if (ev.target.closest && ev.target.closest(".clickable")) return;
          pick(ev);
          const move = (e) => pick(e);
          s.addEventListener("pointermove", move);
          s.addEventListener("pointerup", () => s.removeEventListener("pointermove", move), { once: true });
        });
      }
      return s;
    }
    finish() {
      this.svgEl.append(this.cursor);
      const old = this.root.querySelector("svg");
      if (old) old.replaceWith(this.svgEl); else this.root.append(this.svgEl);
      if (this.cursorX !== null) this.setCursor(this.cursorX);
    }
    setCursor(v) {
      this.cursorX = v;
      if (!this.cursor) return;
      const px = this.x(v);
      this.cursor.setAttribute("x1", px);
      this.cursor.setAttribute("x2", px);
    }
    yAxis(lo, hi, h) {
      const g = svg("g", { class: "axis" });
      const y = (v) => M.top + (1 - (v - lo) / ((hi - lo) || 1)) * (h - M.top - M.bottom);
      for (const t of niceTicks(lo, hi, 3)) {
        g.append(svg("line", { x1: M.left, x2: this.width - M.right, y1: y(t), y2: y(t), class: "grid" }),
          svg("text", { x: M.left - 6, y: y(t) + 4, "text-anchor": "end", text: tickLabel(t) }));
      }
      this.svgEl.append(g);
      return y;
    }
  }

  /* Lines: series = [{name, ys, xs (optional, default index), cls, step: bool}] */
  class LineChart extends Chart {
    constructor(container, opts) {
      super(container, opts);
      for (const s of opts.series) this.legend.append(el("span", { class: `key ${s.cls}`, text: s.name }));
    }
    render() {
      const h = this.opts.height || 120;
      this.frame(h);
      const [x0, x1] = this.opts.xDomain;
      const buckets = Math.max(50, this.width - M.left - M.right);
      const reduced = this.opts.series.map((s) => reduce(s.xs || null, s.ys, x0, x1, buckets));
      let lo = Infinity, hi = -Infinity;
      for (const pts of reduced) for (const p of pts) { if (p[1] < lo) lo = p[1]; if (p[1] > hi) hi = p[1]; }
      if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
      if (lo === hi) { lo -= 1; hi += 1; }
      const pad = (hi - lo) * 0.05;
      const y = this.yAxis(lo - pad, hi + pad, h);
      this.opts.series.forEach((s, i) => {
        const pts = reduced[i];
        if (!pts.length) return;
        let d = "";
        for (let j = 0; j < pts.length; j++) {
          const px = this.x(pts[j][0]).toFixed(1), py = y(pts[j][1]).toFixed(1);
          if (j === 0) d += `M${px},${py}`;
          else if (s.step) d += `H${px}V${py}`;
          else d += `L${px},${py}`;
        }
        if (pts.length === 1) d += "h1";
        this.svgEl.append(svg("path", { d, class: `series ${s.cls}` }));
      });
      this.finish();
    }
  }

  /* Discrete values over steps (actions): one row per value, a mark where it occurs. */
  class RasterChart extends Chart {
    render() {
      const names = this.opts.names, values = this.opts.values;
      const rowH = names.length > 8 ? 9 : 14;
      const h = M.top + M.bottom + rowH * names.length;
      this.frame(h);
      const [x0, x1] = this.opts.xDomain;
      const buckets = Math.max(50, Math.floor(this.width - M.left - M.right));
      const seen = names.map(() => new Uint8Array(buckets));
      const span = (x1 - x0) || 1;
      for (let i = 0; i < values.length; i++) {
        const b = Math.min(buckets - 1, Math.floor(((i - x0) / span) * buckets));
        const a = values[i];
        if (a >= 0 && a < names.length && b >= 0) seen[a][b] = 1;
      }
      const colW = (this.width - M.left - M.right) / buckets;
      const g = svg("g", { class: "axis" });
      names.forEach((name, a) => {
        const yy = M.top + a * rowH;
        g.append(svg("text", { x: M.left - 6, y: yy + rowH - 3, "text-anchor": "end", text: name }));
        let d = "";
        for (let b = 0; b < buckets; b++) {
          if (!seen[a][b]) continue;
          let e = b;
          while (e + 1 < buckets && seen[a][e + 1]) e++;
          d += `M${(M.left + b * colW).toFixed(1)},${yy + 2}h${Math.max(1, (e - b + 1) * colW).toFixed(1)}v${rowH - 4}h${-Math.max(1, (e - b + 1) * colW).toFixed(1)}z`;
          b = e;
        }
        if (d) this.svgEl.append(svg("path", { d, class: `raster a${a % 8}` }));
      });
      this.svgEl.append(g);
      this.finish();
    }
  }

  /* Bands: [{from, to, cls, label, tooltip, data}] drawn on one row, plus optional ticks
   * (planner calls) on a second row; a click on either calls opts.onSelect(item). */
  class BandChart extends Chart {
    render() {
      const rows = this.opts.ticks ? 2 : 1;
      const rowH = 22;
      const h = M.top + M.bottom + rows * rowH + (rows - 1) * 6;
      this.frame(h);
      const labels = svg("g", { class: "axis" });
      labels.append(svg("text", { x: M.left - 6, y: M.top + 15, "text-anchor": "end", text: this.opts.bandLabel || "strategy" }));
      if (this.opts.ticks) labels.append(svg("text", { x: M.left - 6, y: M.top + rowH + 6 + 15, "text-anchor": "end", text: "calls" }));
      this.svgEl.append(labels);
      const g = svg("g", { class: "bands" });
      for (const b of this.opts.bands) {
        const x = this.x(b.from), w = Math.max(1, this.x(b.to) - x);
        const r = svg("rect", { x: x.toFixed(1), y: M.top, width: w.toFixed(1), height: rowH, class: `band clickable ${b.cls}`,
          dataset: { from: b.from, to: b.to, source: b.source } },
          svg("title", { text: b.tooltip }));
        r.addEventListener("click", () => this.opts.onSelect && this.opts.onSelect(b));
        g.append(r);
      }
      this.svgEl.append(g);
      if (this.opts.ticks) {
        const t = svg("g", { class: "ticks" });
        const y = M.top + rowH + 6;
        for (const k of this.opts.ticks) {
          const x = this.x(k.at);
          const mark = svg("rect", { x: (x - 3).toFixed(1), y, width: 6, height: rowH, class: `tick clickable ${k.cls}`,
            dataset: { index: k.index } }, svg("title", { text: k.tooltip }));
          mark.addEventListener("click", () => this.opts.onSelect && this.opts.onSelect(k));
          t.append(mark);
        }
        this.svgEl.append(t);
      }
      this.finish();
    }
  }

  /* A group of charts sharing the x axis and one cursor; re-rendered when the width changes.
     Each chart's figure is watched (ResizeObserver, not window "resize"), so a chart drawn
     before the page grew a scrollbar is redrawn at the width the scrollbar leaves. */
  class Group {
    constructor() { this.charts = []; this.timer = null;
      const later = () => { clearTimeout(this.timer); this.timer = setTimeout(() => this.rerender(), 100); };
      // Redrawn in the observer's callback (before the next paint): no stale frame to see.
      this.observer = new ResizeObserver(() => {
        if (this.charts.some((c) => Math.max(240, Math.floor(c.root.clientWidth || 600)) !== c.width)) this.rerender();
      });
      window.addEventListener("resize", later);
    }
    add(chart) { this.charts.push(chart); chart.render(); this.observer.observe(chart.root); return chart; }
    setCursor(x) { for (const c of this.charts) c.setCursor(x); }
    rerender() { for (const c of this.charts) c.render(); }
  }

  return { LineChart, RasterChart, BandChart, Group, reduce, niceTicks };
})();
