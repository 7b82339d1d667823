// The page: the user's own live session (its id remembered in localStorage), its 3D view,
// the bar, the knowledge-base editor, the live plots from the telemetry websocket, and the
// comparison. window.__lab holds the page's state (session, editor, charts, switches). The
// lab's constants (controllers, scenarios, metric labels, the sweep's grid) come from
// GET /api/meta, defined once in Python; the first steps' strip is remembered in localStorage.
import { call, download, el, href } from "./api.js";
import { Checks } from "./checks.js";
import { Compare } from "./compare.js";
import { Editor } from "./editor.js";
import { Plots } from "./plots.js";

const $ = (id) => document.getElementById(id);
// The page's forms are never submitted (Enter in a field must not reload the page); done here,
// not with inline handlers, which the page's Content-Security-Policy does not allow.
for (const form of document.querySelectorAll("form")) {
  form.addEventListener("submit", (ev) => ev.preventDefault());
}
const STORE_KEY = "expertpid.session";
const CSV_KEY = "expertpid.csv";
const GUIDE_KEY = "expertpid.guide";
const GUIDE_STEPS = ["start", "apply", "compare"];
const TYPED = ["speed", "distance-band", "angle-band", "window", "gain-filter-tau", "rate-limit-linear", "rate-limit-angular"];

/** The first steps' strip: Start; then change a gain and Apply; then Compare. Each step is
 * ticked when done; the strip goes once all are, or on "Got it", and stays gone (localStorage). */
class Guide {
  constructor() {
    try { this.state = JSON.parse(localStorage.getItem(GUIDE_KEY)) || {}; } catch { this.state = {}; }
    $("guide-close").addEventListener("click", () => { this.state.closed = true; this.save(); });
    this.show();
  }

  done(step) {
    if (this.state[step]) return;
    this.state[step] = true;
    this.save();
  }

  save() {
    try { localStorage.setItem(GUIDE_KEY, JSON.stringify(this.state)); } catch { /* private mode */ }
    this.show();
  }

  get finished() { return Boolean(this.state.closed) || GUIDE_STEPS.every((k) => this.state[k]); }

  show() {
    for (const k of GUIDE_STEPS) $(`guide-${k}`).classList.toggle("done", Boolean(this.state[k]));
    const next = GUIDE_STEPS.find((k) => !this.state[k]);
    for (const k of GUIDE_STEPS) $(`guide-${k}`).classList.toggle("next", k === next);
    $("guide").hidden = this.finished;
  }
}

class Lab {
  constructor() {
    this.session = null;
    this.ws = null;
    this.frames = 0;
    this.lastFrame = null;
    try { this.csv = JSON.parse(localStorage.getItem(CSV_KEY)); } catch { this.csv = null; }
    this.guide = new Guide();
    this.editor = new Editor(this);
    this.checks = new Checks(this);
    this.plots = new Plots(this);
    this.compare = new Compare(this);
    this.charts = this.plots.charts;
    // The bar's number fields being typed in (input seen, not yet changed): a session read or
    // event that arrives meanwhile leaves what is typed, which the change then sends.
    this.typing = new Set();
    for (const id of TYPED) {
      $(id).addEventListener("input", () => this.typing.add(id));
      for (const end of ["change", "blur"]) $(id).addEventListener(end, () => this.typing.delete(id));
    }
    this.bindBar();
  }

  message(text, bad = false) {
    $("bar-message").textContent = text;
    $("bar-message").classList.toggle("error", bad);
  }

  async start() {
    const [features, meta] = await Promise.all([call("GET", "/api/page"), call("GET", "/api/meta")]);
    this.features = features.data ?? {};
    if (!meta.ok) { this.message(`The lab's constants did not load: ${meta.problems.join("; ")}`, true); return; }
    this.meta = meta.data;
    this.fillChoices();
    this.compare.setup(this.meta);
    const known = localStorage.getItem(STORE_KEY);
    let s = null;
    if (known) {
      const r = await call("GET", `/api/sessions/${encodeURIComponent(known)}`);
      if (r.ok) s = r.data;
    }
    if (!s) s = await this.newSession();
    if (!s) return;
    this.attach(s);
    await this.editor.load(s.kb.kb_id || "default");
  }

  /** The bar's choices, from GET /api/meta (the uploaded-CSV entry stays last). */
  fillChoices() {
    const options = (names) => names.map((n) => el("option", { value: n, text: n }));
    const csv = $("scenario").querySelector('option[value="csv"]');
    $("scenario").replaceChildren(...options(this.meta.scenarios), csv);
    $("controller").replaceChildren(...options(this.meta.controllers));
    const modes = this.meta.options?.smoothing?.enum;
    if (modes?.length) $("smoothing").replaceChildren(...options(modes));
  }

  async newSession() {
    const r = await call("POST", "/api/sessions", {});
    if (!r.ok) { this.message(`No session: ${r.problems.join("; ")}`, true); return null; }
    localStorage.setItem(STORE_KEY, r.data.id);
    return r.data;
  }

  attach(s) {
    this.session = s;
    this.plots.clear();
    this.sessionChanged(s);
    if (this.features?.viewer) $("viewer").src = href(s.viewer_url);
    else { $("viewer").hidden = true; $("viewer-missing").hidden = false; }
    $("csv").href = href(`/api/sessions/${s.id}/log.csv`);
    this.connect();
  }

  /** Reflect a session read (GET/PATCH/action answers, "settings" events) in the bar. One
   * older than the settings shown (its settings_version lower: an event late on the websocket)
   * keeps them; a field being typed in keeps what is typed. */
  sessionChanged(s) {
    const shown = this.session;
    if (shown?.id === s.id && s.settings_version < shown.settings_version) {
      s = { ...s, settings: shown.settings, settings_version: shown.settings_version };
    }
    this.session = s;
    const st = s.settings;
    const show = (id, value) => { if (!this.typing.has(id)) $(id).value = value; };
    const scen = $("scenario");
    if (String(st.scenario).endsWith(".csv") || this.csv?.session === s.id && st.scenario === this.csv.name) {
      scen.querySelector('option[value="csv"]').disabled = false;
      scen.value = "csv";
    } else {
      scen.value = st.scenario;
    }
    $("controller").value = st.controller;
    $("smoothing").value = st.smoothing;
    show("speed", st.real_time_factor);
    show("distance-band", st.distance_band_m);
    show("angle-band", st.angle_band_deg);
    show("window", st.window_s);
    show("gain-filter-tau", st.gain_filter_tau_s);
    show("rate-limit-linear", st.rate_limit_linear);
    show("rate-limit-angular", st.rate_limit_angular);
    $("session-info").textContent = `session ${s.id}: ${s.state}, t = ${s.t.toFixed(2)} s`;
  }

  bindBar() {
    const act = (name) => async () => {
      const r = await call("POST", `/api/sessions/${this.session.id}/${name}`);
      if (!r.ok) { this.message(r.problems.join("; "), true); return; }
      this.message("");
      this.sessionChanged(r.data);
      if (name === "reset") this.plots.clear();
      if (name === "start") this.guide.done("start");
    };
    $("start").addEventListener("click", act("start"));
    $("pause").addEventListener("click", act("pause"));
    $("reset").addEventListener("click", act("reset"));
    $("new-session").addEventListener("click", async () => {
      if (this.session) await call("DELETE", `/api/sessions/${this.session.id}`);
      const s = await this.newSession();
      if (s) this.attach(s);
    });
    for (const [id, field, conv] of [["controller", "controller", String], ["smoothing", "smoothing", String],
      ["speed", "real_time_factor", Number]]) {
      $(id).addEventListener("change", () => this.patch({ [field]: conv($(id).value) }, [field]));
    }
    $("scenario").addEventListener("change", () => {
      if ($("scenario").value !== "csv") this.patch({ scenario: $("scenario").value }, ["scenario"]);
    });
    $("scenario-file").addEventListener("change", async (ev) => {
      const file = ev.target.files[0];
      if (!file) return;
      const text = await file.text();
      const name = file.name.replace(/[^A-Za-z0-9_.-]+/g, "_").replace(/^(?!.*\.csv$)(.*)$/, "$1.csv").slice(-64);
      const r = await call("PUT", `/api/sessions/${this.session.id}/scenario?name=${encodeURIComponent(name)}`, text, { "Content-Type": "text/csv" });
      if (!r.ok) { this.message(r.problems.join("; "), true); return; }
      this.csv = { session: this.session.id, name, text };
      // Kept for Compare after a reload (the server does not give the upload back).
      try { localStorage.setItem(CSV_KEY, JSON.stringify(this.csv)); } catch { /* too large */ }
      this.message(`Scenario: ${name}`);
      this.sessionChanged(r.data);
    });
    $("plot-window").addEventListener("change", () => {
      this.plots.windowS = Math.max(2, Number($("plot-window").value) || 20);
      this.plots.dirty = true;
    });
    $("freeze").addEventListener("change", () => { this.plots.frozen = $("freeze").checked; this.plots.dirty = true; });
    $("png").addEventListener("click", () => {
      this.plots.savePng().toBlob((b) => download(`session-${this.session.id}-plots.png`, b));
    });
  }

  /** PATCH the session; problems naming one of `fields` are shown in the bar. */
  async patch(body, fields) {
    const r = await call("PATCH", `/api/sessions/${this.session.id}`, body);
    this.lastProblems = r.problems;
    if (!r.ok) {
      this.message(`Not changed: ${r.problems.join("; ")}`, true);
      const fresh = await call("GET", `/api/sessions/${this.session.id}`);
      if (fresh.ok) this.sessionChanged(fresh.data);
      return null;
    }
    this.message(`Changed ${fields.join(", ")}`);
    this.sessionChanged(r.data);
    return r.data;
  }

  connect() {
    if (this.ws) { this.ws.onclose = null; this.ws.close(); }
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}${href(this.session.telemetry_url)}`);
    this.ws = ws;
    const sid = this.session.id;
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === "frame") this.onFrame(m);
      else if (m.type === "event") this.onEvent(m);
    };
    ws.onclose = () => {
      if (this.ws !== ws || this.session?.id !== sid) return;
      setTimeout(async () => {
        const r = await call("GET", `/api/sessions/${sid}`);
        if (r.ok) this.connect();
        else { this.message("The session has expired: a new one was started", true); const s = await this.newSession(); if (s) this.attach(s); }
      }, 1000);
    };
  }

  onFrame(f) {
    this.frames++;
    this.lastFrame = f;
    this.plots.push(f);
    this.editor.light(f.rule.index);
    if (this.session) {
      this.session.state = f.state;
      this.session.t = f.t;
      $("session-info").textContent = `session ${this.session.id}: ${f.state}, t = ${f.t.toFixed(2)} s, rule ${f.rule.name}`;
    }
  }

  onEvent(e) {
    if (e.kind === "rule_switch") this.plots.addSwitch(e.t, e.to.name);
    else if (e.kind === "reset") this.plots.clear();
    else if (e.kind === "error") this.message(`Session stopped: ${e.message}`, true);
    else if (e.kind === "settings" && this.session) {
      this.sessionChanged({ ...this.session, settings: e.settings, settings_version: e.settings_version });
    }
  }
}

const lab = new Lab();
window.__lab = lab;
lab.start().then(() => { lab.ready = true; }, (err) => { lab.message(String(err), true); });
