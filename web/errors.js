// Turn the API's error bodies into sentences an operator can act on (docs/api.md, "Errors").

const STATUS_WORDS = {
  400: "The request was not understood",
  401: "A valid access token is required",
  403: "This token is not allowed to do that",
  404: "Not found",
  409: "Not possible right now",
  422: "Invalid value",
  500: "The service failed while handling this",
  503: "The service is not ready",
};

/** "Value error, must be ≥ control horizon" -> "must be ≥ control horizon". */
function cleanMessage(msg) {
  return String(msg).replace(/^(Value|Assertion) error,\s*/i, "");
}

/** One FastAPI validation item {loc, msg, type} -> "Field 'horizon': must be ≥ control horizon". */
export function describeValidationItem(item) {
  const loc = Array.isArray(item?.loc) ? item.loc.filter((p) => p !== "body" && p !== "query" && p !== "path") : [];
  const msg = cleanMessage(item?.msg ?? "invalid");
  if (!loc.length) return msg.charAt(0).toUpperCase() + msg.slice(1);
  const field = loc.map((p) => (typeof p === "number" ? `[${p}]` : p)).join(".").replace(/\.\[/g, "[");
  return `Field '${field}': ${msg}`;
}

/** A whole error body + HTTP status -> one human sentence. */
export function describeError(status, body) {
  const detail = body && typeof body === "object" ? body.detail : body;
  if (Array.isArray(detail)) {
    const parts = detail.map(describeValidationItem);
    return parts.join("; ") || STATUS_WORDS[status] || `Error ${status}`;
  }
  if (typeof detail === "string" && detail.trim()) {
    const base = STATUS_WORDS[status];
    return status === 409 || !base ? detail : `${base}: ${detail}`;
  }
  if (detail && typeof detail === "object") return JSON.stringify(detail);
  return STATUS_WORDS[status] ? `${STATUS_WORDS[status]} (HTTP ${status})` : `HTTP error ${status}`;
}
