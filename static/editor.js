// The knowledge-base editor: the rule table as a grid of labelled inputs (rows: distance
// ranges, columns: heading-error ranges), thresholds and boundary sides at the headers,
// the draft applied to the session (PUT /api/sessions/{id}/kb) or saved to the library
// (PUT /api/kbs/{id} with If-Match: a 412 shows theirs and never overwrites), versions,
// import/export, the server's 422 problems at their fields, the cell in force lit.
import { call, download, el, fmt, splitProblem } from "./api.js";

const READ_ONLY = ["id", "version", "is_default", "created_at", "updated_at"];
const $ = (id) => document.getElementById(id);

export class Editor {
  constructor(lab) {
    this.lab = lab;
    this.kbId = "default";
    this.etag = null;
    this.version = null;
    this.draft = null;
    this.lit = -1;
    $("kb-load").addEventListener("click", () => this.load($("kb-select").value));
    $("apply").addEventListener("click", () => this.apply());
    $("save").addEventListener("click", () => this.save());
    $("export").addEventListener("click", () => this.export());
    $("import").addEventListener("change", (ev) => this.importFile(ev.target.files[0]));
    $("add-row").addEventListener("click", () => this.addAxis("distance"));
    $("add-col").addEventListener("click", () => this.addAxis("angle"));
    $("kb-name").addEventListener("input", (ev) => { this.draft.name = ev.target.value; });
    $("version-compare").addEventListener("click", () => this.compareVersion());
    $("version-restore").addEventListener("click", () => this.restoreVersion());
    for (const id of ["distance-band", "angle-band", "window", "gain-filter-tau", "rate-limit-linear", "rate-limit-angular"]) {
      $(id).addEventListener("change", () => this.smoothingChanged());
    }
  }

  status(text, bad = false) {
    $("kb-status").textContent = text;
    $("kb-status").classList.toggle("error", bad);
  }

  async listLibrary() {
    const r = await call("GET", "/api/kbs");
    if (!r.ok) return;
    const sel = $("kb-select");
    sel.replaceChildren(...r.data.items.map((k) =>
      el("option", { value: k.id, selected: k.id === this.kbId, text: `${k.name} (${k.id}, v${k.version})` })));
  }

  async load(kbId) {
    const r = await call("GET", `/api/kbs/${encodeURIComponent(kbId)}`);
    if (!r.ok) { this.status(r.problems.join("; "), true); return; }
    this.kbId = kbId;
    window.__tune?.kbChanged();
    this.etag = r.etag;
    this.version = r.data.version;
    this.setDraft(r.data);
    this.status(`${r.data.name}: version ${r.data.version} of "${kbId}"`);
    $("conflict").hidden = true;
    await Promise.all([this.listLibrary(), this.listVersions()]);
  }

  setDraft(doc) {
    const d = structuredClone(doc);
    for (const k of READ_ONLY) delete d[k];
    this.draft = d;
    this.valid = null; // until the server accepts it (the smoothing check of render())
    this.render();
  }

  // --- the grid -------------------------------------------------------------------------

  render() {
    const d = this.draft;
    $("kb-name").value = d.name;
    const grid = $("grid");
    const rows = d.rules.length, cols = d.rules[0]?.length ?? 0;
    const head = el("tr", {}, el("th", { scope: "col", text: "e_l \\ |e_a|" }));
    for (let j = 0; j < cols; j++) head.append(this.header("angle", j, cols));
    const body = [head];
    for (let i = 0; i < rows; i++) {
      const tr = el("tr", {}, this.header("distance", i, rows));
      for (let j = 0; j < cols; j++) tr.append(this.cell(i, j));
      body.push(tr);
    }
    grid.replaceChildren(...body);
    this.light(this.lit);
    this.smoothingChanged(false);
  }

  /** The thresholds and sides the headers show: the draft's last ones the server accepted
   * (a refused value stays in its field, marked, and the header keeps the valid one). */
  shown(axis) {
    const tKey = axis === "distance" ? "distance_thresholds_m" : "angle_thresholds_deg";
    const sKey = axis === "distance" ? "distance_boundaries" : "angle_boundaries";
    const v = this.valid;
    if (v && v[tKey].length === this.draft[tKey].length) return [v[tKey], v[sKey]];
    return [this.draft[tKey], this.draft[sKey]];
  }

  updateRanges() {
    for (const span of $("grid").querySelectorAll(".range[data-axis]")) {
      const axis = span.dataset.axis;
      span.textContent = `${axis === "distance" ? "e_l" : "|e_a|"} ${this.range(axis, Number(span.dataset.k))}`;
    }
  }

  range(axis, k) {
    const [t, sides] = this.shown(axis);
    const unit = axis === "distance" ? " m" : "°";
    const lo = k === 0 ? (axis === "distance" ? "0" : "0") : fmt(t[k - 1]);
    const hi = k === t.length ? (axis === "distance" ? "∞" : "180") : fmt(t[k]);
    const open = k === 0 ? "[" : sides[k - 1] === "above" ? "[" : "(";
    const close = k === t.length ? "]" : sides[k] === "below" ? "]" : ")";
    return `${open}${lo}, ${hi}${close}${unit}`;
  }

  header(axis, k, n) {
    const isD = axis === "distance";
    const key = isD ? "distance" : "angle";
    const tKey = isD ? "distance_thresholds_m" : "angle_thresholds_deg";
    const sKey = isD ? "distance_boundaries" : "angle_boundaries";
    const what = isD ? "row" : "column";
    const th = el("th", { scope: isD ? "row" : "col" }, el("span", { class: "range", "data-axis": key, "data-k": k,
      text: `${isD ? "e_l" : "|e_a|"} ${this.range(key, k)}` }));
    if (k > 0) {
      const m = k - 1;
      const label = `${isD ? "distance" : "angle"} threshold ${m + 1} [${isD ? "m" : "deg"}]`;
      const input = el("input", { type: "number", step: isD ? "0.1" : "1", value: this.draft[tKey][m],
        "aria-label": label, "data-path": `${tKey}[${m}]`, title: label });
      input.addEventListener("change", () => { this.draft[tKey][m] = Number(input.value); this.renderKeepFocus(input); });
      const side = el("select", { "aria-label": `${label}: side of the boundary value`, "data-path": `${sKey}[${m}]`,
        title: "the side the boundary value belongs to" },
        el("option", { value: "below", text: "= below", selected: this.draft[sKey][m] === "below" }),
        el("option", { value: "above", text: "= above", selected: this.draft[sKey][m] === "above" }));
      side.addEventListener("change", () => { this.draft[sKey][m] = side.value; this.renderKeepFocus(side); });
      th.append(el("label", { class: "thr" }, isD ? "from " : "from ", input), side);
    }
    if (n > 1) {
      th.append(el("button", { type: "button", text: "×", title: `remove this ${what}`,
        "aria-label": `remove ${what} ${k + 1}`, onclick: () => this.removeAxis(axis, k) }));
    }
    return th;
  }

  cell(i, j) {
    const c = this.draft.rules[i][j];
    const inferred = new Set(c.inferred || []);
    const where = `rules[${i}][${j}]`;
    const name = el("input", { type: "text", class: "cell-name", value: c.name, "data-path": `${where}.name`,
      "aria-label": `rule ${i + 1},${j + 1} name` });
    name.addEventListener("input", () => { c.name = name.value; });
    const td = el("td", { "data-cell": `${i},${j}` }, name);
    if (inferred.size) td.append(el("span", { class: "badge", text: "inferred", title: `inferred: ${[...inferred].join(", ")}` }));
    // The gains of a rule as GET /api/meta orders them ([channel, term]): a row per channel.
    const paths = this.lab.meta.gain_paths;
    const terms = [...new Set(paths.map(([, g]) => g))];
    const gains = el("div", { class: "gains" }, el("span", {}), ...terms.map((g) => el("span", { text: g })));
    for (const ch of new Set(paths.map(([channel]) => channel))) {
      gains.append(el("span", { text: ch.slice(0, 3), title: ch }));
      for (const [, g] of paths.filter(([channel]) => channel === ch)) {
        const path = `${where}.${ch}.${g}`;
        const input = el("input", { type: "number", step: "0.01", value: c[ch][g], "data-path": path,
          "aria-label": `rule ${c.name} ${ch} ${g}`, class: inferred.has(`${ch}.${g}`) ? "inferred" : null,
          title: inferred.has(`${ch}.${g}`) ? `${ch} ${g} (inferred: the paper's PDF lost it)` : `${ch} ${g}` });
        input.addEventListener("input", () => {
          c[ch][g] = input.value === "" ? null : Number(input.value);
          this.clearProblem(input);
          this.lab.checks?.schedule();
          // A gain typed in is no longer one reconstructed for the paper's lost value.
          if (c.inferred?.includes(`${ch}.${g}`)) {
            c.inferred = c.inferred.filter((k) => k !== `${ch}.${g}`);
            input.classList.remove("inferred");
          }
        });
        gains.append(input);
      }
    }
    td.append(gains);
    return td;
  }

  renderKeepFocus(input) {
    const path = input.dataset.path;
    this.render();
    document.querySelector(`[data-path="${CSS.escape(path)}"]`)?.focus();
  }

  addAxis(axis) {
    const d = this.draft;
    const isD = axis === "distance";
    const t = isD ? d.distance_thresholds_m : d.angle_thresholds_deg;
    const sides = isD ? d.distance_boundaries : d.angle_boundaries;
    const last = t.length ? t[t.length - 1] : 0;
    t.push(isD ? last + 2 : Math.min(179, last + (180 - last) / 2));
    sides.push(sides.length ? sides[sides.length - 1] : "below");
    if (isD) d.rules.push(structuredClone(d.rules[d.rules.length - 1]).map((c) => ({ ...c, name: `${c.name}-2`, inferred: [] })));
    else for (const row of d.rules) row.push({ ...structuredClone(row[row.length - 1]), inferred: [] });
    if (!isD) for (const row of d.rules) row[row.length - 1].name += "-2";
    this.render();
  }

  removeAxis(axis, k) {
    const d = this.draft;
    const isD = axis === "distance";
    const t = isD ? d.distance_thresholds_m : d.angle_thresholds_deg;
    const sides = isD ? d.distance_boundaries : d.angle_boundaries;
    const m = Math.max(0, k - 1); // the boundary below the range goes with it (the first: the one above)
    t.splice(m, 1);
    sides.splice(m, 1);
    if (isD) d.rules.splice(k, 1);
    else for (const row of d.rules) row.splice(k, 1);
    this.render();
  }

  /** Light the cell of rule index `rule` (row-major), as the telemetry says it is in force. */
  light(rule) {
    this.lit = rule;
    const cols = this.draft?.rules[0]?.length ?? 1;
    const want = rule >= 0 ? `${Math.floor(rule / cols)},${rule % cols}` : "";
    for (const td of $("grid").querySelectorAll("td.lit")) if (td.dataset.cell !== want) td.classList.remove("lit");
    if (want) $("grid").querySelector(`td[data-cell="${want}"]`)?.classList.add("lit");
  }

  // --- problems at their fields ---------------------------------------------------------

  clearProblems() {
    for (const f of document.querySelectorAll(".editor [aria-invalid=true]")) f.removeAttribute("aria-invalid");
    for (const m of document.querySelectorAll(".editor .problem")) m.remove();
  }

  clearProblem(field) {
    field.removeAttribute("aria-invalid");
    for (const m of document.querySelectorAll(`.editor .problem[data-field="${CSS.escape(field.dataset.path || "")}"]`)) m.remove();
  }

  /** Show each "path: reason" at its field, one message per field (the ones before are
   * replaced, never added to); returns the problems that have no field here. */
  showProblems(problems, prefix = "") {
    this.clearProblems();
    const rest = [];
    const byField = new Map();
    for (const p of problems) {
      let [path, reason] = splitProblem(p);
      if (prefix && path.startsWith(prefix)) path = path.slice(prefix.length);
      // A problem of a whole list (distance_thresholds_m: must ascend) marks its first field.
      const field = path && (document.querySelector(`.editor [data-path="${CSS.escape(path)}"]`)
        || document.querySelector(`.editor [data-path^="${CSS.escape(path)}["], .editor [data-path^="${CSS.escape(path)}."]`));
      if (!field) { rest.push(p); continue; }
      if (!byField.has(field)) byField.set(field, []);
      byField.get(field).push({ path, text: `${path}: ${reason}` });
    }
    for (const [field, items] of byField) {
      field.setAttribute("aria-invalid", "true");
      const msg = el("span", { class: "problem", "data-for": items[0].path, "data-field": field.dataset.path,
        role: "alert", text: [...new Set(items.map((i) => i.text))].join("; ") });
      field.insertAdjacentElement("afterend", msg);
    }
    return rest;
  }

  // --- apply, save, conflicts -------------------------------------------------------------

  async apply() {
    const sid = this.lab.session?.id;
    if (!sid) return;
    const r = await call("PUT", `/api/sessions/${sid}/kb`, this.draft);
    if (!r.ok) {
      const rest = this.showProblems(r.problems);
      this.status(`Not applied: ${r.problems.length} problem(s)${rest.length ? ": " + rest.join("; ") : " (marked at their fields)"}`, true);
      return false;
    }
    this.clearProblems();
    this.lab.sessionChanged(r.data);
    this.status(`Applied to session ${sid} (sha256 ${String(r.data.kb.sha256 || "").slice(0, 10)}…)`);
    this.lab.guide?.done("apply");
    return true;
  }

  async save() {
    $("refused").hidden = true;
    const r = await call("PUT", `/api/kbs/${encodeURIComponent(this.kbId)}`, this.draft, { "If-Match": this.etag || "*" });
    if (r.status === 412) { await this.conflict(); return; }
    if (r.status === 401 || r.status === 403) { this.refused(r.status); return; }
    if (!r.ok) {
      const rest = this.showProblems(r.problems);
      this.status(`Not saved: ${rest.length ? rest.join("; ") : "see the marked fields"}`, true);
      return;
    }
    this.clearProblems();
    this.etag = r.etag;
    this.version = r.data.version;
    $("conflict").hidden = true;
    this.status(`Saved as version ${r.data.version} of "${this.kbId}"`);
    this.lab.guide?.done("apply");
    await Promise.all([this.listLibrary(), this.listVersions()]);
  }

  /** A save the server refused for want of the instructor's token: said in plain words, the
   * draft kept, and the two things a student can do with it offered. */
  refused(status) {
    const box = $("refused");
    box.replaceChildren(
      el("strong", { text: status === 403 ? "That token is not the instructor's: nothing was saved."
        : "Saving to the shared library is for the instructor: nothing was saved." }),
      el("p", { text: "Your draft is kept. You can keep it as a JSON file, or run it in your own session:" }),
      el("button", { type: "button", id: "refused-export", text: "Export JSON", onclick: () => this.export() }),
      " ",
      el("button", { type: "button", id: "refused-apply", text: "Apply to my session", onclick: async () => {
        if (await this.apply()) box.hidden = true;
      } }),
    );
    box.hidden = false;
    this.status("Not saved: the shared library is the instructor's", true);
  }

  /** Someone saved in between: show what differs, theirs against mine, and offer to load
   * theirs, keep mine (my next Save then replaces theirs) or save mine as a new knowledge
   * base. Nothing is overwritten. */
  async conflict() {
    const r = await call("GET", `/api/kbs/${encodeURIComponent(this.kbId)}`);
    const box = $("conflict");
    if (!r.ok) { this.status(r.problems.join("; "), true); return; }
    const theirs = r.data;
    this.theirs = theirs;
    const rows = diffRows(theirs, this.draft, this.lab.meta.gain_paths);
    const table = el("table", { class: "metrics conflict-diff", "aria-label": "Theirs against mine" },
      el("tr", {}, el("th", { scope: "col", text: "where" }),
        el("th", { scope: "col", class: "theirs", text: `theirs (version ${theirs.version}, saved meanwhile)` }),
        el("th", { scope: "col", class: "mine", text: "mine (your draft)" })),
      ...(rows.length ? rows : [{ where: "nothing", a: "the same content", b: "the same content" }]).map((d) =>
        el("tr", {}, el("th", { scope: "row", text: d.where }), el("td", { class: "theirs", text: d.a }),
          el("td", { class: "mine", text: d.b }))));
    box.replaceChildren(
      el("strong", { text: `Conflict: version ${theirs.version} of "${this.kbId}" was saved by someone else since you loaded version ${this.version}. Your draft is kept; nothing was overwritten.` }),
      table,
      el("button", { type: "button", id: "conflict-reload", text: "Load theirs", title: "discard my draft", onclick: () => this.load(this.kbId) }),
      " ",
      el("button", { type: "button", id: "conflict-keep", text: "Keep mine", title: `keep editing my draft; Save then writes it over version ${theirs.version}`, onclick: () => {
        this.etag = r.etag;
        this.version = theirs.version;
        box.hidden = true;
        this.status(`Kept your draft: Save now writes it as the version after ${theirs.version}`);
      } }),
      " ",
      el("button", { type: "button", id: "conflict-copy", text: "Save mine as new", title: "a new knowledge base in the library; theirs stays", onclick: () => this.saveAsNew() }),
    );
    box.hidden = false;
    this.status(`Not saved: conflict with version ${theirs.version}`, true);
  }

  async saveAsNew() {
    const doc = { ...this.draft, name: `${this.draft.name} (mine)`.slice(0, 100) };
    const r = await call("POST", "/api/kbs", doc);
    if (!r.ok) { this.status(r.problems.join("; "), true); return; }
    $("conflict").hidden = true;
    await this.load(r.data.id);
  }

  // --- versions ---------------------------------------------------------------------------

  async listVersions() {
    const r = await call("GET", `/api/kbs/${encodeURIComponent(this.kbId)}/versions`);
    if (!r.ok) return;
    const items = r.data.items ?? r.data;
    $("version-select").replaceChildren(...items.slice().reverse().map((v) =>
      el("option", { value: v.version, text: `v${v.version} ${v.action}${v.restored_from ? ` (from v${v.restored_from})` : ""}` })));
  }

  async compareVersion() {
    const n = $("version-select").value;
    const r = await call("GET", `/api/kbs/${encodeURIComponent(this.kbId)}/versions/${n}`);
    if (!r.ok) { this.status(r.problems.join("; "), true); return; }
    const doc = r.data.document;
    const changes = doc ? diffDocs(doc, this.draft, this.lab.meta.gain_paths) : ["that version is a deletion"];
    $("version-diff").replaceChildren(el("p", { text: `Version ${n} against the draft: ${changes.length} change(s)` }),
      el("ul", {}, ...changes.map((c) => el("li", { text: c }))));
  }

  async restoreVersion() {
    const n = $("version-select").value;
    const r = await call("POST", `/api/kbs/${encodeURIComponent(this.kbId)}/versions/${n}/restore`, undefined, { "If-Match": this.etag || "*" });
    if (r.status === 412) { await this.conflict(); return; }
    if (!r.ok) { this.status(r.problems.join("; "), true); return; }
    await this.load(this.kbId);
    this.status(`Restored version ${n} as version ${this.version}`);
  }

  // --- import, export ---------------------------------------------------------------------

  export() {
    const text = JSON.stringify(this.draft, null, 2) + "\n";
    download(`${this.draft.name.replace(/[^A-Za-z0-9_.-]+/g, "_") || "kb"}.json`, new Blob([text], { type: "application/json" }));
  }

  async importFile(file) {
    if (!file) return;
    try {
      const doc = JSON.parse(await file.text());
      if (!doc || !Array.isArray(doc.rules)) throw new Error("not a knowledge-base document (no rules)");
      this.setDraft(doc);
      this.status(`Imported ${file.name} as the draft: Apply runs it, Save writes it to "${this.kbId}"`);
    } catch (err) {
      this.status(`${file.name}: ${err.message}`, true);
    }
    $("import").value = "";
  }

  // --- smoothing --------------------------------------------------------------------------

  async smoothingChanged(patch = true) {
    this.lab.checks?.schedule();
    const bands = { distance_band_m: Number($("distance-band").value || 0), angle_band_deg: Number($("angle-band").value || 0) };
    if (patch && this.lab.session) {
      // The other smoothings' numbers, each sent when typed (an empty field keeps the session's).
      const more = {};
      for (const [id, field] of [["window", "window_s"], ["gain-filter-tau", "gain_filter_tau_s"],
        ["rate-limit-linear", "rate_limit_linear"], ["rate-limit-angular", "rate_limit_angular"]]) {
        if ($(id).value !== "") more[field] = Number($(id).value);
      }
      const r = await this.lab.patch({ ...bands, ...more }, ["distance_band_m", "angle_band_deg", ...Object.keys(more)]);
      if (!r) this.showProblems(this.lab.lastProblems ?? []);
    }
    const sent = structuredClone(this.draft);
    const r = await call("POST", "/api/smoothing", { kb: sent, ...bands });
    const table = $("cubics");
    if (r.ok || !r.problems.some((p) => p.startsWith("kb."))) {
      this.valid = sent; // the server accepts this draft: its thresholds are the headers'
      this.updateRanges();
    }
    if (!r.ok) {
      const rest = this.showProblems(r.problems, "kb.");
      table.replaceChildren(el("caption", { class: "problem", text: rest.join("; ") || "see the marked fields" }));
      return;
    }
    const rows = [el("tr", {}, ...["boundary", "a", "b", "c", "d"].map((h) => el("th", { scope: "col", text: h })))];
    for (const [axis, x] of [["distance", "e_l [m]"], ["angle", "|e_a| [rad]"]]) {
      for (const b of r.data[axis]) {
        rows.push(el("tr", {}, el("th", { scope: "row", text: `${x} at ${fmt(b.threshold)} ${b.unit}` }),
          ...["a", "b", "c", "d"].map((k) => el("td", { text: fmt(b.cubic[k], 5) }))));
      }
    }
    table.replaceChildren(el("caption", { text: "weight w(x) = a x³ + b x² + c x + d inside each boundary's band (zero: no band)" }), ...rows);
  }
}

/** What differs between two documents, row by row: {where, a, b} with a's and b's values;
 * paths: the gains of a rule as [channel, term] (GET /api/meta, gain_paths). */
export function diffRows(a, b, paths) {
  const out = [];
  for (const k of ["name", "distance_thresholds_m", "distance_boundaries", "angle_thresholds_deg", "angle_boundaries"]) {
    if (JSON.stringify(a[k]) !== JSON.stringify(b[k])) out.push({ where: k, a: JSON.stringify(a[k]), b: JSON.stringify(b[k]) });
  }
  const rows = Math.max(a.rules.length, b.rules.length);
  for (let i = 0; i < rows; i++) {
    const cols = Math.max(a.rules[i]?.length ?? 0, b.rules[i]?.length ?? 0);
    for (let j = 0; j < cols; j++) {
      const ca = a.rules[i]?.[j], cb = b.rules[i]?.[j];
      if (!ca || !cb) { out.push({ where: `cell ${i + 1},${j + 1}`, a: ca ? "present" : "absent", b: cb ? "present" : "absent" }); continue; }
      if (ca.name !== cb.name) out.push({ where: `cell ${i + 1},${j + 1} name`, a: ca.name, b: cb.name });
      for (const [ch, g] of paths) {
        if (ca[ch][g] !== cb[ch][g]) out.push({ where: `cell ${i + 1},${j + 1} (${ca.name}) ${ch}.${g}`, a: String(ca[ch][g]), b: String(cb[ch][g]) });
      }
    }
  }
  return out;
}

/** The same, as "cell 3,3 (far-behind) angular.kp: 0.65 -> 0.6" lines (a's value first). */
export function diffDocs(a, b, paths) {
  return diffRows(a, b, paths).map((d) => `${d.where}: ${d.a} -> ${d.b}`);
}
