"""Domain errors -> HTTP status codes, in one place."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from service.errors import Conflict, InvalidField, NotFound


def install(app: FastAPI) -> None:
    @app.exception_handler(InvalidField)
    async def _invalid(request: Request, exc: InvalidField) -> JSONResponse:
        loc = ["body", *exc.field.split(".")]
        loc = [int(p) if isinstance(p, str) and p.isdigit() else p for p in loc]
        return JSONResponse(status_code=422, content={"detail": [
            {"loc": loc, "msg": exc.message, "type": "value_error"}]})

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(exc)})
