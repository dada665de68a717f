// A small line plotter on a <canvas>, one per live plot of the lab page (app.js): a plotting
// library's 4.6 MB bundle took 24-33 ms per plot per redraw; this draws one path per trace.
// The title and the legend (or, while the pointer is over the data, the readout of the
// values there) are HTML above the canvas, never over the data; the x axis's label is
// HTML under it. It draws only when told (setData) or resized.
"use strict";

const PLOT_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728"];
//: a trace named "... model" is the lab's model beside the rig: the 3D view's ghost colour
const MODEL_COLOR = "#f59e0b";
const PLOT_FONT = "11px system-ui, sans-serif";
//: the data area's margins inside the canvas, CSS px: the y axis's label and ticks left
const PLOT_MARGIN = { left: 48, right: 10, top: 6, bottom: 16 };
//: CSS px between two tick labels, at least: x and y
const PLOT_TICK_PX = { x: 70, y: 26 };

// A 1-2-5 step near `raw` (> 0): 0.1, 0.2, 0.5, 1, 2, 5, 10, ...
function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(raw));
  const f = raw / p;
  return (f <= 1 ? 1 : f <= 2 ? 2 : f <= 5 ? 5 : 10) * p;
}

// Decimals that tell apart two values one `step` apart.
function stepDecimals(step) { return Math.max(0, -Math.floor(Math.log10(step) + 1e-9)); }

function plotElement(tag, cls, text = "") {
  const el = document.createElement(tag);
  el.className = cls;
  el.textContent = text;
  return el;
}

class LinePlot {
  static draws = 0; // canvas redraws on the page, all plots: tests and benchmarks count them

  /** Builds the plot inside `el`: `axis` and `unit` make the y label ("d, mm"), `names`
   * the traces' legend entries, in the order setData gets their values. */
  constructor(el, { title, axis, unit, names, xLabel }) {
    this.unit = unit;
    this.colors = names.map((name, i) => (name.endsWith(" model") ? MODEL_COLOR : PLOT_COLORS[i]));
    this.yLabel = `${axis}, ${unit}`;
    this.legend = plotElement("span", "plot-legend");
    this.readout = plotElement("output", "plot-readout");
    this.readTime = plotElement("span", "plot-time");
    this.readout.append(this.readTime);
    this.readValues = [];
    names.forEach((name, i) => {
      for (const box of [this.legend, this.readout]) {
        const swatch = plotElement("i", "plot-swatch");
        swatch.style.background = this.colors[i];
        const key = plotElement("span", "plot-key", box === this.readout ? `${name} ` : name);
        key.prepend(swatch);
        box.append(key);
      }
      this.readValues.push(this.readout.lastChild.appendChild(plotElement("b", "")));
    });
    this.readout.hidden = true;
    const head = plotElement("div", "plot-head");
    this.title = plotElement("span", "plot-title", title);
    head.append(this.title, this.legend, this.readout);
    const area = plotElement("div", "plot-area");
    this.canvas = document.createElement("canvas");
    this.canvas.setAttribute("role", "img");
    this.canvas.setAttribute("aria-label", `${title}: ${this.yLabel} against ${xLabel}`);
    this.hoverLine = plotElement("div", "plot-hover");
    this.hoverLine.hidden = true;
    area.append(this.canvas, this.hoverLine);
    el.replaceChildren(head, area, plotElement("div", "plot-xlabel", xLabel));
    // drawn in memory, not on the GPU: a few thousand line segments cost the CPU little,
    // and a GPU canvas queued behind the 3D view's WebGL (software WebGL: the page stalled)
    this.ctx = this.canvas.getContext("2d", { willReadFrequently: true });
    this.width = 0; // the canvas's CSS size, px
    this.height = 0;
    this.t = [];
    this.ys = names.map(() => []);
    this.x0 = 0;
    this.x1 = 1;
    this.cursor = null;
    this.hoverX = null; // the pointer's x on the canvas, CSS px; null: not hovering
    this.decimals = 0; // of the readout's values: one more than the y ticks'
    new ResizeObserver(() => this.resize()).observe(area);
    this.canvas.addEventListener("pointermove", (ev) => this.hover(ev.offsetX));
    this.canvas.addEventListener("pointerleave", () => this.hover(null));
  }

  /** New data: the times `t` (s), one value array per trace (nulls break the line), the
   * time axis's range [x0, x1] and the replay cursor's time (null: none). Draws now. */
  setData(t, ys, x0, x1, cursor) {
    this.t = t;
    this.ys = ys;
    this.x0 = x0;
    this.x1 = x1 > x0 ? x1 : x0 + 1;
    this.cursor = cursor;
    this.draw();
  }

  // The canvas's pixels follow its CSS size and the screen's pixels per CSS px.
  resize() {
    const dpr = window.devicePixelRatio || 1;
    this.width = this.canvas.clientWidth;
    this.height = this.canvas.clientHeight;
    this.canvas.width = Math.round(this.width * dpr);
    this.canvas.height = Math.round(this.height * dpr);
    this.hoverLine.style.top = `${PLOT_MARGIN.top}px`;
    this.hoverLine.style.height = `${Math.max(0, this.height - PLOT_MARGIN.top - PLOT_MARGIN.bottom)}px`;
    this.draw();
  }

  // The y range over the points inside the time range: [lo, hi], padded by 5 %.
  yRange() {
    let lo = Infinity;
    let hi = -Infinity;
    const { t, x0, x1 } = this;
    for (const y of this.ys) {
      for (let i = 0; i < t.length; i++) {
        const v = y[i];
        if (v === null || !Number.isFinite(v) || t[i] < x0 || t[i] > x1) continue;
        if (v < lo) lo = v;
        if (v > hi) hi = v;
      }
    }
    if (lo > hi) return [-1, 1];
    if (hi - lo < 1e-9) {
      const pad = Math.abs(lo) * 0.1 || 1;
      return [lo - pad, hi + pad];
    }
    const pad = 0.05 * (hi - lo);
    return [lo - pad, hi + pad];
  }

  draw() {
    const { ctx, width: w, height: h, t, x0, x1 } = this;
    if (!w || !h) return; // not laid out yet: the ResizeObserver draws
    LinePlot.draws++;
    const dpr = this.canvas.width / w;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const left = PLOT_MARGIN.left;
    const right = w - PLOT_MARGIN.right;
    const top = PLOT_MARGIN.top;
    const bottom = h - PLOT_MARGIN.bottom;
    if (right <= left || bottom <= top) return;
    const [y0, y1] = this.yRange();
    const sx = (right - left) / (x1 - x0);
    const sy = (bottom - top) / (y1 - y0);
    ctx.font = PLOT_FONT;
    ctx.lineWidth = 1;

    // grid and tick labels: 1-2-5 steps
    const xStep = niceStep((x1 - x0) / Math.max(1, (right - left) / PLOT_TICK_PX.x));
    const yStep = niceStep((y1 - y0) / Math.max(1, (bottom - top) / PLOT_TICK_PX.y));
    this.decimals = stepDecimals(yStep) + 1;
    ctx.strokeStyle = "#e5e7eb";
    ctx.fillStyle = "#444";
    ctx.beginPath();
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const xDecimals = stepDecimals(xStep);
    for (let v = Math.ceil(x0 / xStep) * xStep; v <= x1 + 1e-9 * xStep; v += xStep) {
      const x = Math.round(left + (v - x0) * sx) + 0.5;
      ctx.moveTo(x, top);
      ctx.lineTo(x, bottom);
      const label = (Math.abs(v) < 1e-9 * xStep ? 0 : v).toFixed(xDecimals);
      const half = x > w - 24 ? ctx.measureText(label).width / 2 : 0; // none cut at the edge
      ctx.fillText(label, Math.min(x, w - 1 - half), bottom + 3);
    }
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    const yDecimals = stepDecimals(yStep);
    for (let v = Math.ceil(y0 / yStep) * yStep; v <= y1; v += yStep) {
      const y = Math.round(bottom - (v - y0) * sy) + 0.5;
      ctx.moveTo(left, y);
      ctx.lineTo(right, y);
      ctx.fillText((Math.abs(v) < 1e-9 * yStep ? 0 : v).toFixed(yDecimals), left - 4, y);
    }
    ctx.stroke();
    ctx.strokeStyle = "#9ca3af"; // the frame and, in range, the zero line
    ctx.strokeRect(left + 0.5, top + 0.5, right - left - 1, bottom - top - 1);
    if (y0 < 0 && y1 > 0) {
      const y = Math.round(bottom + y0 * sy) + 0.5;
      ctx.beginPath();
      ctx.moveTo(left, y);
      ctx.lineTo(right, y);
      ctx.stroke();
    }
    ctx.save(); // the y axis's label, turned
    ctx.translate(11, (top + bottom) / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.fillText(this.yLabel, 0, 0);
    ctx.restore();

    // the traces: one path each, a null or NaN lifts the pen
    ctx.save();
    ctx.beginPath();
    ctx.rect(left, top, right - left, bottom - top);
    ctx.clip();
    ctx.lineWidth = 1.5;
    ctx.lineJoin = "round";
    this.ys.forEach((y, k) => {
      ctx.strokeStyle = this.colors[k];
      ctx.beginPath();
      let pen = false;
      for (let i = 0; i < t.length; i++) {
        const v = y[i];
        if (v === null || !Number.isFinite(v)) { pen = false; continue; }
        const px = left + (t[i] - x0) * sx;
        const py = bottom - (v - y0) * sy;
        if (pen) ctx.lineTo(px, py);
        else ctx.moveTo(px, py);
        pen = true;
      }
      ctx.stroke();
    });
    if (this.cursor !== null) { // the replay's cursor
      const x = Math.round(left + (this.cursor - x0) * sx) + 0.5;
      ctx.strokeStyle = "#dc2626";
      ctx.lineWidth = 1.5;
      ctx.beginPath();
      ctx.moveTo(x, top);
      ctx.lineTo(x, bottom);
      ctx.stroke();
    }
    ctx.restore();
    if (this.hoverX !== null) this.showReadout(); // the data under the pointer moved
  }

  // The pointer at `x` (CSS px on the canvas; null: it left): the line and the readout.
  hover(x) {
    const inside = x !== null && x >= PLOT_MARGIN.left && x <= this.width - PLOT_MARGIN.right;
    this.hoverX = inside ? x : null;
    this.hoverLine.hidden = !inside;
    this.readout.hidden = !inside;
    this.title.hidden = inside; // the readout, with the traces' names, takes the row
    this.legend.hidden = inside;
    if (!inside) return;
    this.hoverLine.style.left = `${Math.round(x)}px`;
    this.showReadout();
  }

  // The time under the pointer and every trace's value at the nearest sample.
  showReadout() {
    const { t } = this;
    const span = this.width - PLOT_MARGIN.left - PLOT_MARGIN.right;
    const time = this.x0 + ((this.hoverX - PLOT_MARGIN.left) / span) * (this.x1 - this.x0);
    let lo = 0;
    let hi = t.length - 1;
    while (hi - lo > 1) { // t rises: a bisection
      const mid = (lo + hi) >> 1;
      if (t[mid] < time) lo = mid;
      else hi = mid;
    }
    const i = hi > 0 && Math.abs(t[hi] - time) < Math.abs(t[lo] - time) ? hi : lo;
    const near = t.length > 0 && Math.abs(t[i] - time) <= 0.5;
    this.readTime.textContent = `${(near ? t[i] : time).toFixed(2)} s`;
    this.readValues.forEach((el, k) => {
      const v = near ? this.ys[k][i] : null;
      el.textContent = v === null || !Number.isFinite(v) ? "—" : `${v.toFixed(this.decimals)} ${this.unit}`;
    });
  }
}
