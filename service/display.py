"""What each control tick leaves behind: the WS state frame for the dashboard (through the hub)
and, for a tick that solved or fell back, a line in the events log."""

from __future__ import annotations

from service import frames
from service.broadcast import Broadcast
from service.control.loop import TickReport
from service.control.metrics import LoopMetrics
from service.control.obstacles import ObstacleStore
from service.control.settings import ControllerSettings
from service.mission.driver import MissionDriver
from service.playback import Playback
from service.recording import EventLog
from service.station import Json


class Display:
    def __init__(self, mission: MissionDriver, playback: Playback, metrics: LoopMetrics,
                 obstacles: ObstacleStore, settings: ControllerSettings, hub: Broadcast,
                 event_log: EventLog) -> None:
        self.mission = mission
        self.playback = playback
        self.metrics = metrics
        self.obstacles = obstacles
        self.settings = settings
        self.hub = hub
        self.event_log = event_log
        self._paths = frames.PathThrottle()
        self.last_frame: Json | None = None

    def frame(self, report: TickReport) -> Json:
        mission, playback = self.mission, self.playback
        replaying = playback.active is not None
        return frames.state_frame(
            report, metrics=self.metrics, plan=playback.plan if replaying else mission.plan,
            mission_plan=mission.mission_plan, mission_state=mission.state.value,
            progress=mission.progress(), obstacles=self.obstacles,
            sensing_range_m=self.settings.config.avoidance_params.sensing_range,
            replay=playback.status() if replaying else None, paths=self._paths)

    def on_tick(self, report: TickReport) -> None:
        frame = self.frame(report)
        self.last_frame = frame
        self.hub.publish(frame)
        if report.source is not None:
            self.event_log.write({
                "kind": "tick", "t": round(report.t, 3), "tick": report.tick,
                "source": report.source, "solve_ms": self.metrics.solve_ms.last,
                "inputs": {str(k): [round(x, 4) for x in v] for k, v in report.inputs.items()}})
