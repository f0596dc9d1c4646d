"""Shared FastAPI dependencies."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Request

from service.api.security import require_control

if TYPE_CHECKING:
    from service.runtime import Runtime


def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated["Runtime", Depends(get_runtime)]
CONTROL = [Depends(require_control)]
