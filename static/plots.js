// Live plots (uPlot, vendored): the commands applied and unsmoothed, the gains in force, the
// errors e_l and e_a, over a rolling window of the session's simulated time; every rule
// switch marked on the time axis with the rule it switched to. The data of each chart is
// kept in `chart.data` (window.__lab.charts) for anyone, tests included, to read.
import uPlot from "./vendor/uplot/uPlot.esm.js";

const MAX_POINTS = 20000;

function switchMarks(plots) {
  return {
    hooks: {
      draw: [(u) => {
        const ctx = u.ctx;
        const [t0, t1] = [u.scales.x.min, u.scales.x.max];
        ctx.save();
        ctx.font = `${11 * devicePixelRatio}px system-ui, sans-serif`;
        ctx.textBaseline = "top";
        let lastX = -1e9;
        let row = 0;
        for (const s of plots.switches) {
          if (s.t < t0 || s.t > t1) continue;
          const x = Math.round(u.valToPos(s.t, "x", true));
          ctx.strokeStyle = "rgba(150, 40, 160, 0.75)";
          ctx.setLineDash([4 * devicePixelRatio, 3 * devicePixelRatio]);
          ctx.beginPath();
          ctx.moveTo(x, u.bbox.top);
          ctx.lineTo(x, u.bbox.top + u.bbox.height);
          ctx.stroke();
          ctx.setLineDash([]);
          // Labels too close to the previous one go one line lower (three lines, then reuse).
          row = x - lastX > 90 * devicePixelRatio ? 0 : (row + 1) % 3;
          ctx.fillStyle = "rgb(120, 30, 130)";
          ctx.fillText(`→ ${s.name}`, x + 3, u.bbox.top + 2 + row * 13 * devicePixelRatio);
          lastX = x;
        }
        ctx.restore();
      }],
    },
  };
}

const SPECS = {
  u: { title: "Commands [command units]", series: [
    ["u_linear", "#1d4e89", false], ["u_linear unsmoothed", "#1d4e89", true],
    ["u_angular", "#d1495b", false], ["u_angular unsmoothed", "#d1495b", true]] },
  gains: { title: "Gains in force", series: [
    ["kp_a", "#d1495b", false], ["ki_a", "#edae49", false], ["kd_a", "#8d6a9f", false],
    ["kp_l", "#1d4e89", false], ["ki_l", "#00798c", false], ["kd_l", "#66a182", false]] },
  err: { title: "Errors", series: [["e_l [m]", "#1d4e89", false], ["e_a [rad]", "#d1495b", false]] },
};

export class Plots {
  constructor(lab) {
    this.lab = lab;
    this.windowS = 20;
    this.frozen = false;
    this.switches = []; // {t, name}
    this.cols = { u: [[], [], [], [], []], gains: [[], [], [], [], [], [], []], err: [[], [], []] };
    this.charts = {};
    this.dirty = false;
    for (const [key, spec] of Object.entries(SPECS)) {
      const host = document.getElementById(`chart-${key}`);
      const opts = {
        title: spec.title,
        width: this.width(host),
        height: key === "u" ? 200 : 150,
        scales: { x: { time: false } },
        axes: [{ label: "t [s]" }, {}],
        series: [{ label: "t [s]" }, ...spec.series.map(([label, stroke, dash]) => ({
          label, stroke, width: 1.5, dash: dash ? [5, 4] : undefined, spanGaps: true }))],
        plugins: [switchMarks(this)],
        legend: { live: true },
      };
      this.charts[key] = new uPlot(opts, this.cols[key], host);
    }
    window.addEventListener("resize", () => {
      for (const [key, c] of Object.entries(this.charts)) c.setSize({ width: this.width(document.getElementById(`chart-${key}`)), height: c.height });
    });
    const tick = () => {
      if (this.dirty && !this.frozen) this.redraw();
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  }

  width(host) {
    return Math.max(400, host.parentElement.clientWidth - 24);
  }

  clear() {
    for (const cols of Object.values(this.cols)) for (const c of cols) c.length = 0;
    this.switches.length = 0;
    this.lastT = undefined;
    this.dirty = true;
  }

  push(f) {
    if (this.frozen) return;
    if (this.lastT !== undefined && f.t < this.lastT) this.clear(); // a reset
    if (f.t === this.lastT) return;
    this.lastT = f.t;
    const add = (key, values) => {
      const cols = this.cols[key];
      cols[0].push(f.t);
      values.forEach((v, i) => cols[i + 1].push(v));
    };
    add("u", [f.u.linear, f.u.linear_raw, f.u.angular, f.u.angular_raw]);
    const g = f.gains;
    add("gains", [g.kp_a, g.ki_a, g.kd_a, g.kp_l, g.ki_l, g.kd_l]);
    add("err", [f.e_l, f.e_a]);
    this.dirty = true;
  }

  addSwitch(t, name) {
    if (this.frozen) return;
    this.switches.push({ t, name });
    if (this.switches.length > 2000) this.switches.splice(0, 1000);
    this.dirty = true;
  }

  redraw() {
    this.dirty = false;
    for (const [key, cols] of Object.entries(this.cols)) {
      const t = cols[0];
      const last = t.length ? t[t.length - 1] : 0;
      // Keep a little more than the window, and never more than MAX_POINTS.
      let drop = 0;
      while (drop < t.length && (t[drop] < last - 2 * this.windowS || t.length - drop > MAX_POINTS)) drop++;
      if (drop) for (const c of cols) c.splice(0, drop);
      const chart = this.charts[key];
      chart.setData(cols, false);
      chart.setScale("x", { min: Math.max(0, last - this.windowS), max: Math.max(this.windowS, last) });
    }
  }

  savePng() {
    // One image of the three charts, stacked (the canvases only; legends are HTML).
    const canvases = Object.values(this.charts).map((c) => c.ctx.canvas);
    const w = Math.max(...canvases.map((c) => c.width));
    const h = canvases.reduce((s, c) => s + c.height, 0);
    const out = document.createElement("canvas");
    out.width = w;
    out.height = h;
    const ctx = out.getContext("2d");
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, w, h);
    let y = 0;
    for (const c of canvases) { ctx.drawImage(c, 0, y); y += c.height; }
    return out;
  }
}
