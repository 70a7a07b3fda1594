// The JSON API v1 over fetch (same origin: the login cookie authenticates), and a
// poller that never overlaps itself.

export const API = "/api/v1";

export class ApiError extends Error {
  constructor(status, message, retryAfterS = null) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.retryAfterS = retryAfterS;
  }
}

/** `path` with the query parameters that are not null or undefined. */
export function apiURL(path, params = {}) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) {
    if (v !== null && v !== undefined && v !== "") q.set(k, String(v));
  }
  const s = q.toString();
  return s ? `${path}?${s}` : path;
}

let redirecting = false;

async function answer(res) {
  if (res.status === 401 && !redirecting && location.pathname !== "/login") {
    // no (or an expired) login cookie: the login page sets it
    redirecting = true;
    location.assign("/login");
  }
  let body = null;
  const text = await res.text();
  if (text) {
    try {
      body = JSON.parse(text);
    } catch {
      body = null;
    }
  }
  if (!res.ok) {
    const msg = body && typeof body.error === "string" ? body.error : `HTTP ${res.status}`;
    const retry = Number(res.headers.get("Retry-After"));
    throw new ApiError(res.status, msg, Number.isFinite(retry) ? retry : null);
  }
  return body;
}

/** GET a JSON answer; throws ApiError (status 0 when the server cannot be reached). */
export async function getJSON(path, params = {}, signal = undefined) {
  let res;
  try {
    res = await fetch(apiURL(path, params), {
      headers: { Accept: "application/json" }, credentials: "same-origin", signal,
    });
  } catch (exc) {
    if (exc && exc.name === "AbortError") throw exc;
    throw new ApiError(0, "the receiver cannot be reached");
  }
  return answer(res);
}

/** POST a JSON body; returns the JSON answer or throws ApiError. */
export async function postJSON(path, body) {
  let res;
  try {
    res = await fetch(path, {
      method: "POST",
      headers: { "Content-Type": "application/json", Accept: "application/json" },
      credentials: "same-origin",
      body: JSON.stringify(body),
    });
  } catch {
    throw new ApiError(0, "the receiver cannot be reached");
  }
  return answer(res);
}

/** The API path of one vehicle's route: vehiclePath("sun-3", "series"). */
export function vehiclePath(vehicle, route) {
  return `${API}/vehicles/${encodeURIComponent(vehicle)}/${route}`;
}

/**
 * Run `task` now and then `intervalMs` after each run ends (a slow answer never stacks
 * requests); a 429 waits its Retry-After. Errors go to `onError`. Returns
 * `{stop(), now()}`: `now()` runs it again at once (after the current run).
 */
export function poll(task, intervalMs, onError = () => {}) {
  let timer = null;
  let running = false;
  let again = false;
  let stopped = false;
  const run = async () => {
    if (stopped) return;
    if (running) {
      again = true;
      return;
    }
    clearTimeout(timer);
    running = true;
    let wait = intervalMs;
    try {
      await task();
    } catch (exc) {
      if (exc instanceof ApiError && exc.status === 429 && exc.retryAfterS) {
        wait = Math.max(wait, exc.retryAfterS * 1000);
      }
      onError(exc);
    }
    running = false;
    if (stopped) return;
    if (again) {
      again = false;
      timer = setTimeout(run, 0);
    } else {
      timer = setTimeout(run, wait);
    }
  };
  run();
  return {
    stop() {
      stopped = true;
      clearTimeout(timer);
    },
    now: run,
  };
}
