"""Test doubles of the distributed controller's engines (service.mpc.distributed.Engine)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


class WrappedEngine:
    """A LocalEngine of ``factory`` behind the Engine interface, for a test to intercept
    ``solve`` (override it and call ``self.inner.solve``); the rest is forwarded."""

    name = "wrapped"

    def __init__(self, factory: Any, n: int) -> None:
        from service.mpc.distributed import LocalEngine

        self.inner = LocalEngine(factory, n)

    def solve(self, ticks: Sequence[Any]) -> Any:
        return self.inner.solve(ticks)

    def reset(self) -> None:
        self.inner.reset()

    def forget_duals(self) -> None:
        self.inner.forget_duals()

    def close(self) -> None:
        self.inner.close()
