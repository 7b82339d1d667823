// The knowledge base's checks beside the grid (POST /api/kbs/check, kb/check.py): the
// draft is checked as it changes, for the controller and smoothing the page sets; each
// finding in plain words with what to do, and the cells it names marked in the grid.
// The server computes, the page shows.
import { call, el } from "./api.js";

const $ = (id) => document.getElementById(id);
const DELAY_MS = 300;

export class Checks {
  constructor(lab) {
    this.lab = lab;
    this.timer = null;
    this.seq = 0;
    for (const id of ["controller", "smoothing"]) $(id)?.addEventListener("change", () => this.schedule());
  }

  /** Check the editor's draft soon: edits in quick succession make one request. */
  schedule() {
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.run(), DELAY_MS);
  }

  query() {
    const q = new URLSearchParams();
    for (const [key, id] of [["controller", "controller"], ["smoothing", "smoothing"]]) {
      if ($(id)?.value) q.set(key, $(id).value);
    }
    for (const [key, id] of [["distance_band_m", "distance-band"], ["angle_band_deg", "angle-band"], ["window_s", "window"]]) {
      const v = $(id)?.value;
      if (v !== undefined && v !== "") q.set(key, v);
    }
    return q.toString();
  }

  async run() {
    const draft = this.lab.editor.draft;
    if (!draft) return;
    const seq = ++this.seq;
    const r = await call("POST", `/api/kbs/check?${this.query()}`, draft);
    if (seq !== this.seq) return; // a newer draft was sent meanwhile
    const box = $("kb-check");
    box.dataset.state = r.ok ? "done" : "refused";
    this.mark([]);
    if (!r.ok) {
      box.replaceChildren(el("p", { class: "refused", text: `Not checked until the draft is valid: ${r.problems.join("; ")}` }));
      return;
    }
    const counts = { error: 0, warning: 0, info: 0 };
    for (const f of r.data.findings) counts[f.severity] += 1;
    const items = r.data.findings.map((f) => el("li", { class: `finding ${f.severity}`, "data-kind": f.kind },
      el("b", { text: `${f.severity}: ` }), el("span", { class: "where", text: f.where }), ": ",
      el("span", { class: "message", text: f.message }),
      el("div", { class: "advice", text: `What to do: ${f.advice}` })));
    box.replaceChildren(
      el("p", { class: "summary", text: `${counts.error} error(s), ${counts.warning} warning(s), ${counts.info} note(s)` }),
      el("ul", {}, ...items),
      el("p", { class: "hint", text: `Model: ${r.data.model}` }));
    this.mark(r.data.findings);
  }

  /** The worst finding of each cell as a class of its grid cell (check-error, check-warning). */
  mark(findings) {
    for (const td of $("grid").querySelectorAll("td.check-error, td.check-warning")) {
      td.classList.remove("check-error", "check-warning");
    }
    for (const f of findings) {
      if (f.severity === "info") continue;
      for (const [i, j] of f.cells) {
        const td = $("grid").querySelector(`td[data-cell="${i},${j}"]`);
        if (td && !td.classList.contains("check-error")) {
          td.classList.remove("check-warning");
          td.classList.add(f.severity === "error" ? "check-error" : "check-warning");
        }
      }
    }
  }
}
