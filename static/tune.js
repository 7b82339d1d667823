// The Tune panel: a tuning job over REST (POST /api/tune with the objective's weights, the
// budget, the scenarios and seeds, optionally the fixed-gain PID tuned beside it), its
// progress from the job's websocket (/api/tune/{id}/events), Cancel (POST .../cancel, which
// keeps the best found so far); the result opens as a draft in the editor, its report
// (figures and tables, GET .../report.html) below, and it can be applied to the session or
// saved to the library (the instructor's token). Defaults come from GET /api/meta's `tune`.
// It reaches the page's state through window.__lab (the editor, the session).
import { call, el, fmt, href } from "./api.js";

const $ = (id) => document.getElementById(id);
const lab = () => window.__lab || null;
// Fields of a result shown as they are, and those shown elsewhere (the draft, the store).
const HIDDEN = new Set(["document", "stored"]);

class Tune {
  constructor() {
    this.job = null;
    this.ws = null;
    this.result = null;
    $("tune-start").addEventListener("click", () => this.start());
    $("tune-cancel").addEventListener("click", () => this.cancel());
    $("tune-draft").addEventListener("click", () => this.openDraft());
    $("tune-apply").addEventListener("click", () => lab()?.editor.apply());
    $("tune-save").addEventListener("click", () => lab()?.editor.save());
  }

  status(text, bad = false) {
    $("tune-status").textContent = text;
    $("tune-status").classList.toggle("error", bad);
  }

  /** The form, from GET /api/meta (defaults of POST /api/tune; the scenarios built in). */
  setup(meta) {
    const d = meta.tune;
    $("tune-weights").replaceChildren(...Object.entries(d.objective).map(([k, v]) =>
      el("label", {}, `${k} `, el("input", { type: "number", min: "0", step: "0.05", value: v,
        "data-weight": k, "aria-label": `objective weight ${k}` }))));
    $("tune-budget").value = d.budget;
    $("tune-seeds").value = d.seeds;
    $("tune-duration").value = d.duration_s;
    $("tune-baseline").checked = Boolean(d.baseline);
    $("tune-scenarios").replaceChildren(...meta.scenarios.map((name) =>
      el("label", {}, el("input", { type: "checkbox", value: name, checked: d.scenarios.includes(name),
        "data-scenario": name, "aria-label": `tune on ${name}` }), ` ${name}`)));
    this.kbChanged();
  }

  kbChanged() {
    const ed = lab()?.editor;
    $("tune-kb").textContent = ed ? `"${ed.kbId}" as stored in the library` : "";
  }

  body() {
    const objective = {};
    for (const input of document.querySelectorAll("#tune-weights input")) objective[input.dataset.weight] = Number(input.value);
    return {
      kb: lab()?.editor.kbId ?? "default",
      scenarios: [...document.querySelectorAll("#tune-scenarios input:checked")].map((i) => i.value),
      seeds: Number($("tune-seeds").value),
      budget: Number($("tune-budget").value),
      duration_s: Number($("tune-duration").value),
      objective,
      baseline: $("tune-baseline").checked,
      report: true,
    };
  }

  markProblems(problems) {
    for (const f of document.querySelectorAll("#tune [aria-invalid=true]")) f.removeAttribute("aria-invalid");
    const fields = { budget: "tune-budget", seeds: "tune-seeds", duration_s: "tune-duration" };
    for (const p of problems) {
      const path = p.split(":")[0];
      const [head, sub] = path.split(".");
      const field = head === "objective" ? document.querySelector(`#tune-weights [data-weight="${sub}"]`)
        : head === "scenarios" ? $("tune-scenarios").querySelector("input") : $(fields[head] ?? "");
      field?.setAttribute("aria-invalid", "true");
    }
  }

  async start() {
    const body = this.body();
    this.markProblems([]);
    this.status("Starting…");
    const r = await call("POST", "/api/tune", body);
    if (!r.ok) { this.markProblems(r.problems); this.status(`Not started: ${r.problems.join("; ")}`, true); return; }
    this.job = r.data;
    this.request = body;
    $("tune-start").disabled = true;
    $("tune-cancel").disabled = false;
    this.progress(r.data);
    this.follow(r.data.id);
  }

  /** The job's websocket: one snapshot per change, the last when it has ended. */
  follow(id) {
    if (this.ws) { this.ws.onclose = null; this.ws.close(); }
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}${href(`/api/tune/${encodeURIComponent(id)}/events`)}`);
    this.ws = ws;
    ws.onmessage = (ev) => {
      const snap = JSON.parse(ev.data);
      this.job = snap;
      this.progress(snap);
      if (!["queued", "running"].includes(snap.state)) this.ended(snap);
    };
    ws.onclose = async () => {
      if (this.ws !== ws) return;
      this.ws = null;
      // Closed before the end (a proxy, a restart): read the job once by REST.
      if (this.job && ["queued", "running"].includes(this.job.state)) {
        const r = await call("GET", `/api/tune/${encodeURIComponent(id)}`);
        if (r.ok && !["queued", "running"].includes(r.data.state)) this.ended(r.data);
        else if (r.ok) setTimeout(() => this.follow(id), 1000);
        else this.status(`The job is gone: ${r.problems.join("; ")}`, true);
      }
    };
  }

  progress(snap) {
    const bar = $("tune-progress");
    bar.max = snap.budget || 1;
    bar.value = snap.evaluations || 0;
    const best = snap.best_objective == null ? "" : `, best objective ${fmt(snap.best_objective)}`;
    const eta = snap.eta_s == null ? "" : `, about ${fmt(snap.eta_s, 2)} s left`;
    if (["queued", "running"].includes(snap.state)) {
      this.status(`${snap.state}: ${snap.evaluations} of ${snap.budget} evaluations, generation ${snap.generation}${best}${eta}`);
    }
  }

  async cancel() {
    if (!this.job) return;
    $("tune-cancel").disabled = true;
    const r = await call("POST", `/api/tune/${encodeURIComponent(this.job.id)}/cancel`);
    if (!r.ok) this.status(`Not cancelled: ${r.problems.join("; ")}`, true);
    else this.status("Cancelling: the best found so far is kept…");
  }

  async ended(snap) {
    if (this.done === snap.id) return;
    this.done = snap.id;
    $("tune-start").disabled = false;
    $("tune-cancel").disabled = true;
    if (snap.state === "failed" || !snap.result) {
      this.status(`Tuning ${snap.state}${snap.error ? `: ${snap.error}` : ""}`, true);
      return;
    }
    this.result = snap.result;
    const res = snap.result;
    this.status(`Tuning ${snap.state} after ${res.evaluations} evaluations (${res.stopped}): objective ${fmt(res.objective_before)} -> ${fmt(res.objective_after)}. The result is the editor's draft: Apply runs it in your session, Save stores it.`);
    this.renderSummary(res);
    $("tune-result").hidden = false;
    await this.openDraft();
    if (snap.report) await this.showReport(snap.id);
    else $("tune-report").replaceChildren(el("p", { class: "hint", text: "This job has no report (cancelled before it was written)." }));
  }

  /** The tuned document as the editor's draft, over a fresh read of the tuned knowledge base
   * (so that Save writes the version after the one the job started from, or finds a conflict). */
  async openDraft() {
    const ed = lab()?.editor;
    if (!ed || !this.result) return;
    const kb = this.request?.kb ?? ed.kbId;
    if (ed.kbId !== kb || !ed.etag) await ed.load(kb);
    else {
      const r = await call("GET", `/api/kbs/${encodeURIComponent(kb)}`);
      if (r.ok) { ed.etag = r.etag; ed.version = r.data.version; }
    }
    ed.setDraft(this.result.document);
    ed.status(`The tuned draft of "${kb}" (not applied, not saved): Apply runs it in your session, Save writes it to the library`);
  }

  /** Every scalar of the result (figures added later show up too), flattened one level. */
  renderSummary(res) {
    const rows = [];
    const add = (k, v) => {
      if (v === null || typeof v !== "object") rows.push([k, typeof v === "number" ? fmt(v) : String(v)]);
      else if (Array.isArray(v)) rows.push([k, v.every((x) => typeof x === "number") ? `${v.length} values, last ${fmt(v.at(-1))}` : `${v.length} items`]);
      else for (const [k2, v2] of Object.entries(v)) {
        if (v2 !== null && typeof v2 === "object") rows.push([`${k}.${k2}`, Array.isArray(v2) ? `${v2.length} values` : JSON.stringify(v2)]);
        else rows.push([`${k}.${k2}`, typeof v2 === "number" ? fmt(v2) : String(v2)]);
      }
    };
    for (const [k, v] of Object.entries(res)) if (!HIDDEN.has(k)) add(k, v);
    if (res.stored) rows.push(["stored", `version ${res.stored.version} of "${res.stored.id}"`]);
    $("tune-summary").replaceChildren(el("caption", { text: "The job's result" }),
      ...rows.map(([k, v]) => el("tr", {}, el("th", { scope: "row", text: k }), el("td", { "data-field": k, text: v }))));
  }

  async showReport(id) {
    const r = await call("GET", `/api/tune/${encodeURIComponent(id)}/report.html`);
    const box = $("tune-report");
    if (!r.ok) { box.replaceChildren(el("p", { class: "message error", text: r.problems.join("; ") })); return; }
    const doc = new DOMParser().parseFromString(`<div>${r.data}</div>`, "text/html");
    for (const img of doc.querySelectorAll("img")) img.setAttribute("loading", "lazy");
    box.replaceChildren(...doc.body.firstElementChild.childNodes);
  }
}

function install() {
  const tune = new Tune();
  window.__tune = tune;
  const wait = () => {
    const l = lab();
    if (l?.meta) tune.setup(l.meta);
    else setTimeout(wait, 50);
  };
  wait();
}

if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", install);
else install();
