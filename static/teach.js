// Teaching: the instructor's token (kept in sessionStorage: this browser tab only, and only
// once GET /api/whoami has accepted it: a wrong token changes nothing), the instructor's panel
// (every live session, updated live; one watched read-only in the 3D view; shown when whoami
// says this tab is the instructor, so a student's page never probes a 401) and the exercises
// with their checks. Added beside the page's own modules; it reaches the
// page's state through window.__lab (the session, the editor's draft).
import { call, el, fmt } from "./api.js";

const TOKEN_KEY = "expertpid.instructorToken";
const STUDENT_KEY = "expertpid.student";
const POLL_MS = 2000;
const $ = (id) => document.getElementById(id);

export function token() {
  try { return sessionStorage.getItem(TOKEN_KEY) || ""; } catch { return ""; }
}

// Every request of the page to its own server carries the token once it is entered, so that
// the library's writes (Save, Restore, ...) work for the instructor without changing them.
const pageFetch = window.fetch.bind(window);
window.fetch = (input, init = {}) => {
  const url = new URL(typeof input === "string" ? input : input.url, location.href);
  const t = token();
  if (t && url.origin === location.origin) {
    const headers = new Headers(init.headers || (typeof input === "string" ? undefined : input.headers));
    if (!headers.has("Authorization")) headers.set("Authorization", `Bearer ${t}`);
    init = { ...init, headers };
  }
  return pageFetch(input, init);
};

function lab() { return window.__lab || null; }

// --- the token -------------------------------------------------------------------------

/** The role of this tab: GET /api/whoami with the kept token (or `candidate`, before it is
 * kept: that one request is the only one that carries it). */
export async function whoami(candidate) {
  const headers = candidate ? { Authorization: `Bearer ${candidate}` } : {};
  const r = await pageFetch(new URL("api/whoami", document.baseURI), { headers: candidate ? headers : authHeaders() });
  return r.ok ? r.json() : { role: "student", open: false, token: "none" };
}

function authHeaders() {
  const t = token();
  return t ? { Authorization: `Bearer ${t}` } : {};
}

function tokenForm(onChange) {
  const input = el("input", { id: "instructor-token", type: "password", size: "14",
    autocomplete: "off", placeholder: "instructor token", "aria-label": "Instructor token" });
  const state = el("span", { id: "instructor-state", class: "teach-muted", role: "status" });
  const show = (who, note = "") => {
    state.classList.toggle("error", Boolean(note));
    state.textContent = note || (who.open ? "" : who.role === "instructor" ? "instructor" : "");
  };
  const use = el("button", { id: "instructor-use", type: "button", text: "Use", onclick: async () => {
    const candidate = input.value.trim();
    if (!candidate) return;
    const who = await whoami(candidate);
    if (who.token !== "accepted") {
      // Refused by the server before anything keeps or sends it: the tab's role is unchanged.
      input.setAttribute("aria-invalid", "true");
      show(who, "not the instructor's token: nothing changed");
      return;
    }
    input.removeAttribute("aria-invalid");
    try { sessionStorage.setItem(TOKEN_KEY, candidate); } catch { /* private mode */ }
    input.value = "";
    show(who);
    onChange(who);
  } });
  const forget = el("button", { id: "instructor-forget", type: "button", text: "Forget", onclick: async () => {
    try { sessionStorage.removeItem(TOKEN_KEY); } catch { /* nothing kept */ }
    const who = await whoami();
    show(who);
    onChange(who);
  } });
  input.addEventListener("keydown", (ev) => { if (ev.key === "Enter") use.click(); });
  input.addEventListener("input", () => { input.removeAttribute("aria-invalid"); state.textContent = ""; });
  return { form: el("form", { class: "teach-token", onsubmit: (ev) => ev.preventDefault() },
    el("label", {}, "Token ", input), use, forget, state), show };
}

// --- exercises ---------------------------------------------------------------------------

class Exercises {
  constructor(root) {
    this.root = root;
    this.list = el("div", { id: "exercise-list" });
    const name = el("input", { id: "student-name", type: "text", size: "12", maxlength: "64",
      value: sessionStorage.getItem(STUDENT_KEY) || "", placeholder: "for the instructor" });
    name.addEventListener("change", () => sessionStorage.setItem(STUDENT_KEY, name.value.trim()));
    this.name = name;
    root.append(el("h2", { id: "exercises-title", text: "Exercises" }),
      el("div", { class: "teach-tools" }, el("label", {}, "Your name ", name),
        el("span", { class: "teach-muted", text: "Check runs the knowledge base on the exercise's cases (the batch engine, as expertpid run)." })),
      this.list);
  }

  async load() {
    const r = await call("GET", "api/exercises");
    this.list.replaceChildren();
    if (!r.ok) { this.list.append(el("p", { class: "message error", text: r.problems.join("; ") })); return; }
    if (!r.data.items.length) this.list.append(el("p", { class: "teach-muted", text: "No exercises on this server." }));
    for (const ex of r.data.items) this.list.append(this.card(ex));
  }

  card(ex) {
    const out = el("div", { class: "exercise-result", role: "status" });
    const check = async (source) => {
      const body = { ...source };
      const who = this.name.value.trim();
      if (who) body.student = who;
      out.replaceChildren(el("span", { class: "teach-muted", text: "checking..." }));
      const r = await call("POST", `api/exercises/${encodeURIComponent(ex.id)}/check`, body);
      out.replaceChildren(r.ok ? this.result(r.data) : el("ul", { class: "teach-problems" },
        ...r.problems.map((p) => el("li", { text: p }))));
    };
    const session = el("button", { type: "button", class: "check-session", text: "Check my session",
      title: "the knowledge base the session runs (Apply a draft first)", onclick: () => {
        const s = lab()?.session;
        if (!s) { out.textContent = "no session yet"; return; }
        check({ session_id: s.id });
      } });
    const draft = el("button", { type: "button", class: "check-draft", text: "Check the draft",
      title: "the editor's draft, as it is now", onclick: () => {
        const d = lab()?.editor?.draft;
        if (!d) { out.textContent = "no draft loaded"; return; }
        check({ document: d });
      } });
    const cases = ex.cases.map((c) => `${c.name} (seeds ${c.seeds.join(", ")}${c.options.controller ? `, ${c.options.controller}` : ""})`).join("; ");
    return el("article", { class: "exercise", id: `exercise-${ex.id}`, "data-exercise": ex.id },
      el("h3", { text: ex.title }),
      el("p", { class: "exercise-text", text: ex.text }),
      el("p", { class: "teach-muted" }, `Cases: ${cases}. You may change: `,
        ...ex.may_change.map((p) => el("code", { text: p })), "."),
      el("ul", { class: "exercise-goals" }, ...ex.goals.map((g) => el("li", { text: g.label }))),
      el("div", { class: "teach-tools" }, session, draft), out);
  }

  result(res) {
    const rows = res.goals.map((g) => el("tr", { class: g.met ? "met" : "not-met" },
      el("th", { text: g.label }), el("td", { text: fmt(g.figure) }),
      el("td", { class: g.met ? "yes" : "no", text: g.met ? "met" : "not met" })));
    return el("div", {},
      el("strong", { class: res.passed ? "teach-pass" : "teach-fail",
        text: res.passed ? "All goals met." : "Not yet: some goals are not met." }),
      el("table", { class: "metrics exercise-goals-table" },
        el("tr", {}, el("th", { text: "goal" }), el("th", { text: "figure" }), el("th", { text: "" })), ...rows));
  }
}

// --- the instructor's panel -----------------------------------------------------------

class Instructor {
  constructor(root) {
    this.root = root;
    this.timer = null;
    this.watching = null;
    this.status = el("p", { id: "instructor-status", class: "message", role: "status" });
    this.table = el("table", { id: "sessions-table", class: "metrics", "aria-label": "Live sessions" });
    this.results = el("table", { id: "results-table", class: "metrics", "aria-label": "Exercise results" });
    this.watch = el("div", { id: "watch", class: "teach-watch", hidden: true });
    root.append(el("h2", { id: "instructor-title", text: "Instructor: live sessions" }), this.status,
      el("div", { class: "table-wrap" }, this.table), this.watch,
      el("h3", { text: "Exercise results" }), el("div", { class: "table-wrap" }, this.results));
  }

  start() {
    this.stop();
    const tick = async () => {
      const shown = await this.refresh();
      this.root.hidden = !shown;
      if (shown) this.timer = setTimeout(tick, POLL_MS);
    };
    tick();
  }

  stop() { if (this.timer) clearTimeout(this.timer); this.timer = null; }

  /** One poll; false when this browser is not the instructor (401/403). */
  async refresh() {
    const r = await call("GET", "api/sessions");
    if (r.status === 401 || r.status === 403) { this.unwatch(); return false; }
    if (!r.ok) { this.status.textContent = r.problems.join("; "); return true; }
    const mine = lab()?.session?.id;
    this.status.textContent = `${r.data.items.length} live session(s); updated ${new Date().toLocaleTimeString()}` +
      (token() ? "" : " (open mode: no instructor token on this server)");
    const head = el("tr", {}, ...["session", "state", "t [s]", "scenario", "controller", "knowledge base",
      "avg dev [m]", "overshoot [m]", "idle [s]", "exercises", ""].map((h) => el("th", { text: h })));
    const rows = r.data.items.map((s) => {
      const kb = s.kb.kb_id ? `${s.kb.kb_id} v${s.kb.version}` : `draft ${String(s.kb.sha256).slice(0, 8)}`;
      const ex = Object.entries(s.exercises).map(([id, e]) => `${id}: ${e.passed ? "passed" : `${e.met.length}/${e.met.length + e.not_met.length}`}`).join(", ");
      return el("tr", { "data-session": s.id, class: s.id === this.watching ? "watched" : undefined },
        el("th", { text: s.id.slice(0, 8) + (s.id === mine ? " (this tab)" : "") }), el("td", { text: s.state }),
        el("td", { text: fmt(s.t, 4) }), el("td", { text: s.scenario }), el("td", { text: s.controller }),
        el("td", { text: kb }), el("td", { text: fmt(s.metrics.average_deviation_m) }),
        el("td", { text: fmt(s.metrics.overshoot_m) }), el("td", { text: fmt(s.idle_s, 3) }),
        el("td", { text: ex || "-" }),
        el("td", {}, el("button", { type: "button", class: "watch-button", text: s.id === this.watching ? "Stop" : "Watch",
          onclick: () => (s.id === this.watching ? this.unwatch() : this.show(s.id)) })));
    });
    this.table.replaceChildren(head, ...rows);
    if (this.watching && !r.data.items.some((s) => s.id === this.watching)) this.unwatch();
    const res = await call("GET", "api/exercises/results");
    if (res.ok) {
      this.results.replaceChildren(
        el("tr", {}, ...["student", "exercise", "passed", "goals met", "not met", "checked"].map((h) => el("th", { text: h }))),
        ...res.data.items.map((e) => el("tr", {},
          el("th", { text: e.student }), el("td", { text: e.exercise }),
          el("td", { class: e.passed ? "yes" : "no", text: e.passed ? "yes" : "no" }),
          el("td", { text: e.met.join("; ") || "-" }), el("td", { text: e.not_met.join("; ") || "-" }),
          el("td", { text: new Date(e.checked_at * 1000).toLocaleTimeString() }))));
    }
    return true;
  }

  /** The session's 3D view, read-only: its watch URL, whose websocket the server lets carry
   * nothing but the camera (app/live/viewer.py), so watching never starts, pauses or drags
   * anything in the student's session; a layer over it also keeps the panel from looking
   * clickable. */
  show(id) {
    this.unwatch();
    this.watching = id;
    const viewer = lab()?.features?.viewer;
    const frame = viewer
      ? el("iframe", { id: "watch-frame", title: `3D view of session ${id} (read-only)`, src: `viser/${encodeURIComponent(id)}/watch/`, tabindex: "-1" })
      : el("p", { class: "teach-muted", text: "The 3D view is not installed on this server (viser); the table above is live." });
    this.watch.replaceChildren(el("strong", { text: `Watching ${id.slice(0, 8)} (read-only)` }),
      el("div", { class: "teach-watch-box" }, frame, el("div", { class: "teach-shield", "aria-hidden": "true" })));
    this.watch.hidden = false;
    this.refresh();
  }

  unwatch() {
    this.watching = null;
    this.watch.replaceChildren();
    this.watch.hidden = true;
  }
}

// --- on the page -------------------------------------------------------------------------

function install() {
  const main = document.querySelector("main");
  const instructorRoot = el("section", { id: "instructor", class: "teach", hidden: true, "aria-labelledby": "instructor-title" });
  const exercisesRoot = el("section", { id: "exercises", class: "teach", "aria-labelledby": "exercises-title" });
  main.append(instructorRoot, exercisesRoot);
  const instructor = new Instructor(instructorRoot);
  const exercises = new Exercises(exercisesRoot);
  const role = (who) => {
    window.__teach.role = who;
    if (who.role === "instructor") instructor.start();
    else { instructor.stop(); instructor.unwatch(); instructorRoot.hidden = true; }
  };
  const tokens = tokenForm(role);
  document.querySelector(".bar").append(tokens.form);
  window.__teach = { instructor, exercises, token, whoami, role: null };
  exercises.load();
  whoami().then((who) => {
    if (who.token === "refused") { // a kept token the server no longer takes
      try { sessionStorage.removeItem(TOKEN_KEY); } catch { /* nothing kept */ }
    }
    tokens.show(who);
    role(who);
  });
}

if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", install);
else install();
