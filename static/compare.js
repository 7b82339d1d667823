// Compare: POST /api/compare (the CLI's `compare --json`) on the session's scenario and
// settings with the editor's draft; every figure `expertpid compare` prints, in its order and
// with its labels and units (GET /api/meta's `metrics`), each linked to its definition
// (/doc/metrics#key), and the three trajectories in one x-y plot. Sweep: POST /api/sweep on
// the grid typed in (the CLI's defaults, from /api/meta), a table of where the paper's
// direction holds. Each keeps its own status line.
import { call, el, fmt, href } from "./api.js";

const $ = (id) => document.getElementById(id);
const COLORS = { pid: "#6c757d", expert: "#d1495b", "expert-smooth": "#1d4e89", reference: "#edae49" };
const EXTRA_COLORS = ["#1d4e89", "#2a9d8f", "#8e44ad", "#e76f51", "#264653", "#b5838d", "#588157"];

const pick = (m, key) => key.split(".").reduce((o, k) => (o == null ? o : o[k]), m);

export class Compare {
  constructor(lab) {
    this.lab = lab;
    this.result = null;
    this.sweepResult = null;
    this.metrics = [];
    $("compare").addEventListener("click", () => this.compare());
    $("sweep").addEventListener("click", () => this.sweep());
  }

  /** The rows and the sweep's grid, from GET /api/meta. */
  setup(meta) {
    this.metrics = meta.metrics;
    this.controllers = meta.controllers;
    this.checks = meta.sweep.checks;
    $("sweep-scales").value = meta.sweep.scales.map((v) => fmt(v)).join(", ");
    $("sweep-speeds").value = meta.sweep.speeds.map((v) => fmt(v)).join(", ");
  }

  status(text, bad = false, id = "compare-status") {
    $(id).textContent = text;
    $(id).classList.toggle("error", bad);
  }

  body() {
    const s = { ...(this.lab.session?.settings ?? {}) };
    for (const k of ["kb_id", "kb_version", "real_time_factor", "controller"]) delete s[k];
    const body = { ...s, kb: this.lab.editor.draft };
    if ($("compare-smoothings").checked) body.smoothings = ["all"];
    if ($("compare-controllers").checked) body.controllers = [...this.controllers];
    if (String(s.scenario).endsWith(".csv")) {
      const csv = this.lab.csv;
      if (!csv || csv.session !== this.lab.session.id || csv.name !== s.scenario) return null;
      body.scenario_csv = csv.text;
    }
    return body;
  }

  noCsv() {
    this.status(`The scenario ${this.lab.session?.settings.scenario} was uploaded elsewhere: choose its CSV file in the bar again to compare on it`, true);
  }

  async compare() {
    const body = this.body();
    if (!body) { this.noCsv(); return; }
    this.status("Comparing…");
    const r = await call("POST", "/api/compare", body);
    if (!r.ok) {
      const rest = this.lab.editor.showProblems(r.problems, "kb.");
      this.status(`Not compared: ${rest.length ? rest.join("; ") : "see the marked fields of the editor"}`, true);
      return;
    }
    this.result = r.data;
    this.request = body;
    this.lab.guide.done("compare");
    $("compare-empty").hidden = true;
    $("xy").hidden = false;
    const how = [
      body.controllers ? "every controller" : "",
      r.data.smoothings.length ? "every smoothing" : `expert-smooth with ${r.data.smoothing} smoothing`,
    ].filter(Boolean).join(", ");
    this.status(`${r.data.scenario}, seed ${r.data.seed}, ${fmt(r.data.duration_s)} s, ${how}, knowledge base "${r.data.kb_name}"${r.data.diverged.length ? " — " + r.data.diverged.join("; ") : ""}`);
    this.renderMetrics(r.data.metrics);
    this.drawXY(r.data.trajectories);
  }

  renderMetrics(metrics) {
    const head = el("tr", {}, el("th", { scope: "col", text: "controller" }),
      ...this.metrics.map((m) => el("th", { scope: "col", "data-key": m.key },
        el("a", { href: href(`/doc/${m.doc}`), text: m.label, title: `definition of ${m.key}`, target: "_blank" }),
        el("span", { class: "unit", text: m.unit || "\u00a0" }))));
    const rows = Object.entries(metrics).map(([name, m]) => el("tr", { "data-controller": name },
      el("th", { scope: "row", text: name }),
      ...this.metrics.map(({ key }) => el("td", { "data-key": key, text: fmt(pick(m, key)) }))));
    $("metrics").replaceChildren(el("caption", { text: "Table 2, simulated: lower is better" }), head, ...rows);
  }

  drawXY(traj) {
    const canvas = $("xy");
    const ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height, pad = 34;
    ctx.clearRect(0, 0, W, H);
    const names = Object.keys(traj);
    if (!names.length) return;
    let [x0, x1, y0, y1] = [Infinity, -Infinity, Infinity, -Infinity];
    for (const n of names) {
      traj[n].x.forEach((x, i) => {
        const y = traj[n].y[i];
        if (x == null || y == null) return;
        x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
      });
    }
    const span = Math.max(x1 - x0, y1 - y0, 1e-6) * 1.08;
    const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
    const scale = Math.min(W - 2 * pad, H - 2 * pad) / span;
    const px = (x) => W / 2 + (x - cx) * scale;
    const py = (y) => H / 2 - (y - cy) * scale;
    ctx.fillStyle = "#fff";
    ctx.fillRect(0, 0, W, H);
    // A 1 m grid, labelled.
    ctx.strokeStyle = "#e5e8ec";
    ctx.fillStyle = "#6b7280";
    ctx.font = "11px system-ui, sans-serif";
    const step = span > 20 ? 5 : span > 8 ? 2 : span > 3 ? 1 : 0.5;
    for (let g = Math.ceil((cx - span / 2) / step) * step; g <= cx + span / 2; g += step) {
      ctx.beginPath(); ctx.moveTo(px(g), 0); ctx.lineTo(px(g), H); ctx.stroke();
      ctx.fillText(fmt(g, 3), px(g) + 2, H - 4);
    }
    for (let g = Math.ceil((cy - span / 2) / step) * step; g <= cy + span / 2; g += step) {
      ctx.beginPath(); ctx.moveTo(0, py(g)); ctx.lineTo(W, py(g)); ctx.stroke();
      ctx.fillText(fmt(g, 3), 2, py(g) - 2);
    }
    // The paper's three in their colours; the related work's controllers and expert-smooth:MODE
    // rows (every smoothing) in others.
    const paper = ["reference", "pid", "expert-smooth", "expert"];
    const order = [...paper, ...names.filter((n) => !paper.includes(n))];
    const color = (n) => COLORS[n] ?? EXTRA_COLORS[order.indexOf(n) % EXTRA_COLORS.length];
    for (const n of order) {
      const t = traj[n];
      if (!t) continue;
      ctx.strokeStyle = color(n);
      ctx.lineWidth = n === "reference" ? 1 : 2;
      ctx.setLineDash(n === "reference" ? [5, 4] : n === "expert" ? [2, 2] : []);
      ctx.beginPath();
      t.x.forEach((x, i) => { if (x != null) (i ? ctx.lineTo : ctx.moveTo).call(ctx, px(x), py(t.y[i])); });
      ctx.stroke();
    }
    ctx.setLineDash([]);
    let ly = 14;
    for (const n of [...order.slice(1), "reference"].filter((k) => traj[k])) {
      ctx.fillStyle = color(n);
      ctx.fillRect(W - 150, ly - 8, 14, 3);
      ctx.fillStyle = "#1b1f24";
      ctx.fillText(n === "reference" ? "UAV (reference point)" : n, W - 130, ly - 3);
      ly += 15;
    }
    ctx.fillText("x [m] →, y [m] ↑", pad, 14);
  }

  /** "1, 2, 4" -> [1, 2, 4]; null (and the status says where) when it is not a list of numbers. */
  grid(id, what) {
    const text = $(id).value.trim();
    const values = text.split(/[\s,;]+/).filter(Boolean).map(Number);
    if (!values.length || values.some((v) => !Number.isFinite(v))) {
      this.status(`Not swept: ${what}: ${JSON.stringify(text)} is not a list of numbers`, true, "sweep-status");
      $(id).setAttribute("aria-invalid", "true");
      return null;
    }
    $(id).removeAttribute("aria-invalid");
    return values;
  }

  async sweep() {
    const body = this.body();
    if (!body) { this.noCsv(); return; }
    const scales = this.grid("sweep-scales", "scales");
    const speeds = scales && this.grid("sweep-speeds", "speeds");
    if (!scales || !speeds) return;
    body.scales = scales;
    body.speeds = speeds;
    this.status(`Sweeping ${scales.length} x ${speeds.length} grid points…`, false, "sweep-status");
    const r = await call("POST", "/api/sweep", body);
    if (!r.ok) {
      for (const [id, key] of [["sweep-scales", "scales"], ["sweep-speeds", "speeds"]]) {
        if (r.problems.some((p) => p.startsWith(`${key}:`))) $(id).setAttribute("aria-invalid", "true");
      }
      this.status(`Not swept: ${r.problems.join("; ")}`, true, "sweep-status");
      return;
    }
    this.sweepResult = r.data;
    this.sweepRequest = body;
    this.status(`Sweep of ${r.data.scenario}: where expert-smooth beats the PID as the paper says (jump_halved: smoothing at most halves the jumps)`, false, "sweep-status");
    const checks = this.checks ?? r.data.checks;
    const head = el("tr", {}, el("th", { scope: "col", text: "scale" }), el("th", { scope: "col", text: "v_max [m/s]" }),
      ...checks.map((c) => el("th", { scope: "col", text: c })));
    const rows = r.data.rows.map((row) => el("tr", {}, el("th", { scope: "row", text: fmt(row.command_scale) }),
      el("td", { text: fmt(row.speed_max_m_s) }),
      ...checks.map((c) => el("td", { class: row.holds[c] ? "yes" : "no", "data-check": c, text: row.holds[c] ? "yes" : "no" }))));
    $("sweep-table").replaceChildren(el("caption", { text: "Where the paper's direction holds" }), head, ...rows);
  }
}
