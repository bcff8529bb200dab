// The gateway's REST API (/api/v1): the key from session storage as a Bearer header, typed
// errors from the gateway's JSON error body ({"error": {status, type, message}}).

const KEY_SLOT = "lidar-ips.key";
export const ROLES = ["viewer", "operator", "admin"];

/** A request the gateway refused (or could not answer): status, type and its message. */
export class ApiError extends Error {
  constructor(status, type, message) {
    super(message);
    this.status = status;
    this.type = type;
  }
  /** One line for a person: what was refused and why. */
  describe() {
    if (this.status === 0) return `The gateway cannot be reached (${this.message})`;
    const why = {
      401: "the key was refused", 403: "not allowed for this key", 404: "not found",
      409: "conflicts with the current state", 413: "too large", 422: "invalid",
      503: "the gateway is unavailable",
    }[this.status] ?? "refused";
    return `${why} (${this.status}): ${this.message}`;
  }
}

export const session = {
  key: () => sessionStorage.getItem(KEY_SLOT),
  set: (key) => sessionStorage.setItem(KEY_SLOT, key),
  clear: () => sessionStorage.removeItem(KEY_SLOT),
  /** The signed-in key's {key_id, name, role}, set by signIn. */
  me: null,
};

/** Whether the signed-in key has at least `role`. */
export function can(role) {
  return session.me !== null && ROLES.indexOf(session.me.role) >= ROLES.indexOf(role);
}

/** Why a control needing `role` is disabled, or "" when the key may use it. */
export function whyNot(role) {
  if (can(role)) return "";
  return `Needs the ${role} role; this key (${session.me?.name ?? "?"}) is ${session.me?.role ?? "not signed in"}.`;
}

async function request(method, path, { body, raw, query, accept, contentType } = {}) {
  const url = new URL(`/api/v1${path}`, location.origin);
  for (const [k, v] of Object.entries(query ?? {})) {
    if (v !== undefined && v !== null && v !== "") url.searchParams.set(k, String(v));
  }
  const headers = { Authorization: `Bearer ${session.key() ?? ""}` };
  let payload;
  if (raw !== undefined) {
    payload = raw;
    if (contentType) headers["Content-Type"] = contentType;
  }
  else if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  if (accept) headers.Accept = accept;
  let res;
  try {
    res = await fetch(url, { method, headers, body: payload });
  } catch (exc) {
    throw new ApiError(0, "network", String(exc.message ?? exc));
  }
  if (!res.ok) {
    let type = "error", message = res.statusText;
    try {
      const err = (await res.json()).error;
      type = err.type;
      message = err.message;
    } catch { /* not our JSON body: keep the status text */ }
    throw new ApiError(res.status, type, message);
  }
  return res;
}

async function json(method, path, opts) {
  const res = await request(method, path, opts);
  return res.status === 204 ? null : res.json();
}

export const api = {
  get: (path, query) => json("GET", path, { query }),
  post: (path, body, query) => json("POST", path, { body, query }),
  put: (path, body) => json("PUT", path, { body }),
  patch: (path, body) => json("PATCH", path, { body }),
  del: (path) => json("DELETE", path),
  /** POST a text body of `contentType` (a YAML site document). */
  postText: async (path, text, contentType) => (await request("POST", path, { raw: text, contentType })).json(),
  /** The raw response (exports: CSV, GeoJSON). */
  fetch: (path, query) => request("GET", path, { query }),
};

const enc = encodeURIComponent;
export const paths = {
  site: (s) => `/sites/${enc(s)}`,
  refs: (s) => `/sites/${enc(s)}/references`,
  ref: (s, r) => `/sites/${enc(s)}/references/${enc(r)}`,
  runs: (s) => `/sites/${enc(s)}/calibration-runs`,
  run: (s, id) => `/sites/${enc(s)}/calibration-runs/${id}`,
  cal: (s, id) => `/sites/${enc(s)}/calibrations/${id}`,
  node: (n) => `/nodes/${enc(n)}`,
};

/** Sign in with `key`: kept in session storage once the gateway accepts it. */
export async function signIn(key) {
  session.set(key);
  try {
    session.me = await api.get("/me");
  } catch (exc) {
    session.clear();
    session.me = null;
    throw exc;
  }
  return session.me;
}
