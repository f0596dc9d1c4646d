"""Domain errors -> HTTP status codes, in one place; request validation errors made small.

A 422 names the field and says what is wrong without echoing what was sent at length: a body of
megabytes must not come back in the error, and a NaN or Infinity it held must not make the error
itself unserialisable (strict JSON has no such numbers), which is what turned them into a 500.
"""

from __future__ import annotations

import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from service.errors import Conflict, InvalidField, NotFound

MAX_ERRORS = 10          # a body with 100,000 bad items gets the first ten
MAX_TEXT = 120           # characters of a string echoed back (field names, inputs, messages)
MAX_LOC = 12             # path elements of a field name


def _text(value: str, limit: int = MAX_TEXT) -> str:
    return value if len(value) <= limit else value[:limit] + f"... ({len(value)} characters)"


def safe_value(value: Any) -> Any:
    """A short, strict-JSON stand-in for something the client sent (or ``None`` to omit it)."""
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)      # "nan", "inf", "-inf"
    if isinstance(value, int):
        if abs(value) < 10**15:
            return value
        if abs(value) < 10**300:
            return _text(f"{value:.3e}")
        # Beyond a float (and Python's int-to-text digit limit): say how big, not what.
        return f"<integer of about {int(value.bit_length() * math.log10(2)) + 1} digits>"
    if isinstance(value, str):
        return _text(value)
    if isinstance(value, list | tuple | dict):
        return f"<{type(value).__name__} of {len(value)} items>"
    return _text(type(value).__name__)


def _loc(loc: Any) -> list[str | int]:
    out: list[str | int] = []
    for part in list(loc)[:MAX_LOC]:
        out.append(part if isinstance(part, int) and not isinstance(part, bool)
                   else _text(str(part), 60))
    return out


def small_errors(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for err in errors[:MAX_ERRORS]:
        item: dict[str, Any] = {"loc": _loc(err.get("loc", ())),
                                "msg": _text(str(err.get("msg", "invalid")), 300),
                                "type": _text(str(err.get("type", "value_error")), 60)}
        if "input" in err:
            item["input"] = safe_value(err["input"])
        ctx = err.get("ctx")
        if isinstance(ctx, dict):
            item["ctx"] = {_text(str(k), 40): safe_value(v) if isinstance(v, int | float | str)
                           else _text(str(v)) for k, v in list(ctx.items())[:5]}
        out.append(item)
    if len(errors) > MAX_ERRORS:
        out.append({"loc": [], "msg": f"... and {len(errors) - MAX_ERRORS} more errors",
                    "type": "truncated"})
    return out


def install(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": small_errors(list(exc.errors()))})

    @app.exception_handler(InvalidField)
    async def _invalid(request: Request, exc: InvalidField) -> JSONResponse:
        loc = ["body", *exc.field.split(".")]
        loc = [int(p) if isinstance(p, str) and p.isdigit() else p for p in loc]
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": _loc(loc), "msg": _text(exc.message, 500), "type": "value_error"}]})

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": _text(str(exc), 500)})

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": _text(str(exc), 500)})
