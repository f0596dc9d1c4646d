"""A controller that cannot keep up, said once: one event when most recent solves miss their
deadline, one when it keeps up again, instead of one fallback event per late tick.

Live swarm64 on a loaded 2-core machine missed the deadline on hundreds of ticks in a row; each
tick emitted "shifted: solve missed its deadline", which told the operator nothing the first one
had not, and the take-off timeout that followed did not say why. The monitor keeps the last
``window`` ticks with a solve; past ``enter`` late ones it declares the controller overloaded,
with the solve times against the deadline; under ``leave`` it declares it caught up (the gap
between the two keeps it from flapping). While overloaded the loop holds back the per-tick
"missed its deadline" events (every late solve is still counted in the metrics and flown by the
same fallback policy), and :meth:`OverloadMonitor.cause` is what a phase that timed out names.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

OVERLOAD_WINDOW = 50      # ticks with a solve (5 s at 10 Hz)
OVERLOAD_ENTER = 0.3      # fraction of them late: overloaded
OVERLOAD_LEAVE = 0.1      # fraction of them late: keeping up again


@dataclass
class OverloadMonitor:
    window: int = OVERLOAD_WINDOW
    enter: float = OVERLOAD_ENTER
    leave: float = OVERLOAD_LEAVE
    overloaded: bool = False
    episodes: int = 0                     # times it became overloaded
    last_message: str | None = None       # the last "overloaded" message (cause of a timeout)
    _late: deque[bool] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if self.window < 1 or not 0.0 <= self.leave < self.enter <= 1.0:
            raise ValueError(f"OverloadMonitor: window {self.window} must be >= 1 and "
                             f"0 <= leave {self.leave} < enter {self.enter} <= 1")
        self._late = deque(maxlen=self.window)

    def observe(self, late: bool, solve_ms: Callable[[], dict[str, float | None]],
                deadline_ms: float) -> tuple[str, str] | None:
        """Record one tick with a solve; returns (level, message) when the state changes.
        ``solve_ms``: the loop's solve-time summary (median, p95, ...), asked for only then."""
        self._late.append(bool(late))
        if len(self._late) < self.window:
            return None
        n_late = sum(self._late)
        share = n_late / len(self._late)
        if not self.overloaded and share >= self.enter:
            self.overloaded = True
            self.episodes += 1
            self.last_message = (
                f"controller overloaded: {n_late} of the last {len(self._late)} solves missed "
                f"their {deadline_ms:.0f} ms deadline (solve {_figures(solve_ms())}); the "
                "vehicles fly shifted plans or brake meanwhile, further late ticks are counted "
                "but not reported one by one. Fewer vehicles, a shorter horizon, more workers or "
                "a less loaded machine let it keep up")
            return "warning", self.last_message
        if self.overloaded and share <= self.leave:
            self.overloaded = False
            return "info", (f"controller keeping up again: {n_late} of the last "
                            f"{len(self._late)} solves late")
        return None

    def cause(self) -> str | None:
        """Why a phase may have run out of time: the overload now, or the last one."""
        if self.last_message is None:
            return None
        return self.last_message if self.overloaded else f"earlier, {self.last_message}"


def _figures(solve_ms: dict[str, float | None]) -> str:
    parts = [f"{key} {value:.0f} ms" for key in ("median", "p95", "max")
             if (value := solve_ms.get(key)) is not None]
    return ", ".join(parts) or "times unknown"
