"""What each control tick leaves behind: the WS state frame for the dashboard (through the hub)
and, for a tick that solved or fell back, a line in the events log."""

from __future__ import annotations

from typing import TYPE_CHECKING

from service import frames
from service.control.loop import TickReport
from service.station import Json

if TYPE_CHECKING:
    from service.runtime import Runtime


class Display:
    def __init__(self, runtime: Runtime) -> None:
        self._rt = runtime
        self._paths = frames.PathThrottle()
        self.last_frame: Json | None = None

    def frame(self, report: TickReport) -> Json:
        rt = self._rt
        mission, loop, playback = rt.mission, rt.loop, rt.playback
        replaying = playback.active is not None
        plan = playback.plan if replaying else (mission.plan if mission else None)
        return frames.state_frame(
            report, metrics=loop.metrics if loop else None, plan=plan,
            mission_plan=mission.mission_plan if mission else None,
            mission_state=mission.state.value if mission else "idle",
            progress=mission.progress() if mission else 0.0, obstacles=rt.obstacles,
            sensing_range_m=rt.settings.config.avoidance_params.sensing_range,
            replay=playback.status() if replaying else None, paths=self._paths)

    def on_tick(self, report: TickReport) -> None:
        frame = self.frame(report)
        self.last_frame = frame
        self._rt.hub.publish(frame)
        if report.source is not None:
            loop = self._rt.loop
            self._rt.event_log.write({
                "kind": "tick", "t": round(report.t, 3), "tick": report.tick,
                "source": report.source,
                "solve_ms": loop.metrics.solve_ms.last if loop else None,
                "inputs": {str(k): [round(x, 4) for x in v] for k, v in report.inputs.items()}})
