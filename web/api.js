// REST client for docs/api.md: JSON in and out, Bearer token from sessionStorage, errors as
// ApiError carrying a sentence for the operator.
import { describeError } from "./errors.js";

const TOKEN_KEY = "formation-gcs.token";

export class ApiError extends Error {
  constructor(status, message, body) {
    super(message);
    this.status = status;
    this.body = body;
  }
}

export const auth = {
  required: false,
  /** Called with no arguments when a request was refused for want of a token. */
  onUnauthorized: () => {},
  get token() {
    return sessionStorage.getItem(TOKEN_KEY) || "";
  },
  set token(value) {
    if (value) sessionStorage.setItem(TOKEN_KEY, value);
    else sessionStorage.removeItem(TOKEN_KEY);
  },
};

/**
 * Call the API. Resolves with the parsed JSON body (null for 204); rejects with ApiError whose
 * message is already in words (422 -> "Field 'horizon': must be ≥ control horizon").
 */
export async function api(method, path, body = undefined) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (auth.token) headers.Authorization = `Bearer ${auth.token}`;
  let response;
  try {
    response = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      cache: "no-store",
    });
  } catch (err) {
    throw new ApiError(0, `The service cannot be reached (${err.message || err})`, null);
  }
  const text = await response.text();
  let parsed = null;
  if (text) {
    try {
      parsed = JSON.parse(text);
    } catch {
      parsed = text;
    }
  }
  if (!response.ok) {
    if (response.status === 401) auth.onUnauthorized();
    throw new ApiError(response.status, describeError(response.status, parsed), parsed);
  }
  return parsed;
}

export const get = (path) => api("GET", path);
export const post = (path, body) => api("POST", path, body);
export const put = (path, body) => api("PUT", path, body);
export const del = (path) => api("DELETE", path);

/** Ask the service whether control needs a token (GET /api/auth never needs one). */
export async function loadAuth() {
  try {
    const info = await get("/api/auth");
    auth.required = Boolean(info?.required);
  } catch {
    auth.required = false;
  }
  return auth.required;
}
