// REST helpers: every call returns {ok, status, data, etag, problems}; rejections carry the
// server's "field: reason" problems unchanged, so that the page can show them at their field.

/** The page's own folder: "/" on its own host, "/lab/" behind a proxy's path prefix. */
export const BASE = new URL(".", document.baseURI).pathname;

/** An app path ("/api/...", as the server names them) under the page's folder. */
export function href(path) {
  return path.startsWith("/") ? BASE + path.slice(1) : path;
}

export async function call(method, url, body, headers = {}) {
  const init = { method, headers: { ...headers } };
  if (body !== undefined) {
    if (typeof body === "string") {
      init.body = body;
    } else {
      init.body = JSON.stringify(body);
      init.headers["Content-Type"] = "application/json";
    }
  }
  let res;
  try {
    res = await fetch(href(url), init);
  } catch (err) {
    return { ok: false, status: 0, data: null, etag: null, problems: [`(network): ${err}`] };
  }
  const type = res.headers.get("Content-Type") || "";
  let data = null;
  if (res.status !== 204) data = type.includes("json") ? await res.json() : await res.text();
  const problems = !res.ok && data && Array.isArray(data.problems) ? data.problems : [];
  if (!res.ok && !problems.length) problems.push(`(${res.status}): ${data?.detail ?? res.statusText}`);
  return { ok: res.ok, status: res.status, data, etag: res.headers.get("ETag"), problems };
}

/** "rules[0][1].angular.kp: must be >= 0" -> ["rules[0][1].angular.kp", "must be >= 0"] */
export function splitProblem(p) {
  const i = p.indexOf(": ");
  return i < 0 ? ["", p] : [p.slice(0, i), p.slice(i + 2)];
}

export function download(name, blob) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 60_000);  // a busy browser may start late
}

export function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c);
  return e;
}

export function fmt(v, digits = 4) {
  if (v === null || v === undefined) return "n/a";
  if (Number.isInteger(v)) return String(v);
  return Number(v).toPrecision(digits).replace(/\.?0+(e|$)/, "$1");
}
