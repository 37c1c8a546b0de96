// Time plots on a plain <canvas>: no library, nothing loaded from elsewhere (docs/architecture.md, "The view").
"use strict";

const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
  "#bcbd22", "#17becf"];

function colorOf(agent) { return COLORS[(agent - 1) % COLORS.length]; }

// One plot: several series (one per follower) of [t, value] against time, linear or log10 in y,
// optional horizontal bound lines, optional marks (e.g. fallbacks) and a cursor (the replay's instant).
class TimePlot {
  constructor(parent, title, options) {
    this.title = title;
    this.log = Boolean(options.log);
    this.bounds = options.bounds || [];
    this.canvas = document.createElement("canvas");
    this.canvas.dataset.title = title;
    parent.appendChild(this.canvas);
  }

  draw(series, t0, t1, cursor, marks) {
    const c = this.canvas;
    const ratio = window.devicePixelRatio || 1;
    const w = c.clientWidth || 300, h = c.clientHeight || 170;
    if (c.width !== Math.round(w * ratio)) { c.width = Math.round(w * ratio); c.height = Math.round(h * ratio); }
    const g = c.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.clearRect(0, 0, w, h);
    const left = 52, right = 8, top = 18, bottom = 20;
    const f = (v) => (this.log ? (v > 0 ? Math.log10(v) : NaN) : v);
    let lo = Infinity, hi = -Infinity, points = 0;
    for (const s of series) {
      for (const [t, v] of s.points) {
        if (t < t0 || t > t1) continue;
        const y = f(v);
        if (Number.isFinite(y)) { lo = Math.min(lo, y); hi = Math.max(hi, y); points += 1; }
      }
    }
    for (const b of this.bounds) { const y = f(b); if (Number.isFinite(y)) { lo = Math.min(lo, y); hi = Math.max(hi, y); } }
    if (!Number.isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-12) { hi += this.log ? 1 : 0.5; lo -= this.log ? 1 : 0.5; }
    const pad = (hi - lo) * 0.06; lo -= pad; hi += pad;
    const X = (t) => left + ((t - t0) / Math.max(1e-9, t1 - t0)) * (w - left - right);
    const Y = (y) => top + (1 - (y - lo) / (hi - lo)) * (h - top - bottom);
    g.fillStyle = "#323f4b"; g.font = "11px system-ui, sans-serif"; g.fillText(this.title, left, 12);
    g.strokeStyle = "#e4e7eb"; g.fillStyle = "#7b8794"; g.lineWidth = 1; g.font = "10px system-ui, sans-serif";
    for (let k = 0; k <= 4; k += 1) {
      const y = lo + ((hi - lo) * k) / 4;
      g.beginPath(); g.moveTo(left, Y(y)); g.lineTo(w - right, Y(y)); g.stroke();
      const label = this.log ? Math.pow(10, y).toExponential(0) : (Math.abs(y) < 1e-3 && y !== 0 ? y.toExponential(1) : y.toPrecision(3));
      g.fillText(label, 2, Y(y) + 3);
    }
    g.fillText(t0.toFixed(1) + " s", left, h - 5);
    g.fillText(t1.toFixed(1) + " s", w - right - 40, h - 5);
    g.setLineDash([5, 3]); g.strokeStyle = "#c81e1e";
    for (const b of this.bounds) { const y = f(b); g.beginPath(); g.moveTo(left, Y(y)); g.lineTo(w - right, Y(y)); g.stroke(); }
    g.setLineDash([]);
    for (const s of series) {
      g.strokeStyle = colorOf(s.agent); g.lineWidth = 1.3; g.beginPath();
      let pen = false;
      for (const [t, v] of s.points) {
        const y = f(v);
        if (t < t0 || t > t1 || !Number.isFinite(y)) { pen = false; continue; }
        if (pen) g.lineTo(X(t), Y(y)); else g.moveTo(X(t), Y(y));
        pen = true;
      }
      g.stroke();
    }
    if (marks) {
      for (const m of marks) {
        const y = f(m.v);
        if (m.t < t0 || m.t > t1 || !Number.isFinite(y)) continue;
        g.fillStyle = "#c81e1e"; g.fillRect(X(m.t) - 2, Y(y) - 2, 4, 4);
      }
    }
    if (cursor !== null && cursor !== undefined) {
      g.strokeStyle = "#111"; g.beginPath(); g.moveTo(X(cursor), top); g.lineTo(X(cursor), h - bottom); g.stroke();
    }
    this.canvas.dataset.points = String(points);
  }
}

window.TimePlot = TimePlot;
window.colorOf = colorOf;
