"""/api/recordings (list, download) and /api/replay (inside a running service)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter
from fastapi import Path as PathParam
from fastapi.responses import StreamingResponse

from service.api.deps import CONTROL, RuntimeDep
from service.api.models import ReplaySeek, ReplaySpeed, ReplayStart, ReplayStatus
from service.bounds import RECORDING_NAME_MAX
from service.recording import (
    RecordingNotFound,
    events_path_for,
    iter_file,
    list_recordings,
    resolve,
    snapshot_size,
)

router = APIRouter(tags=["recordings"])
# A name longer than any file name is refused here (422), not by the file system (500).
NamePath = PathParam(max_length=RECORDING_NAME_MAX)


@router.get("/api/recordings")
async def get_recordings(rt: RuntimeDep) -> dict[str, Any]:
    items = await asyncio.to_thread(list_recordings, rt.config.record_dir)
    return {"recordings": items}


def _snapshot(path: Path, size: int, media_type: str, filename: str) -> StreamingResponse:
    # The size is fixed before the first byte goes out: a file that grows meanwhile (the running
    # session's) is served as it was, ending on a record (or line) boundary.
    return StreamingResponse(iter_file(path, size), media_type=media_type, headers={
        "Content-Length": str(size),
        "Content-Disposition": f'attachment; filename="{filename}"'})


@router.get("/api/recordings/{name}")
async def download_recording(rt: RuntimeDep, name: str = NamePath) -> StreamingResponse:
    path = resolve(rt.config.record_dir, name)
    live = rt.live_recording()
    known_end = live[1] if live is not None and live[0].resolve() == path.resolve() else None
    size = await asyncio.to_thread(snapshot_size, path, known_end=known_end)
    return _snapshot(path, size, "application/octet-stream", name)


@router.get("/api/recordings/{name}/events")
async def download_events(rt: RuntimeDep, name: str = NamePath) -> StreamingResponse:
    path = events_path_for(resolve(rt.config.record_dir, name))
    if not path.is_file():
        raise RecordingNotFound(f"recording {name!r} has no events log")
    size = await asyncio.to_thread(snapshot_size, path, lines=True)
    return _snapshot(path, size, "application/x-ndjson", path.name)


@router.get("/api/replay", response_model=ReplayStatus)
async def get_replay(rt: RuntimeDep) -> ReplayStatus:
    return ReplayStatus.model_validate(rt.replay_status())


@router.post("/api/replay", dependencies=CONTROL, response_model=ReplayStatus)
async def start_replay(body: ReplayStart, rt: RuntimeDep) -> ReplayStatus:
    return ReplayStatus.model_validate(await rt.start_replay(body.name, body.speed, body.shadow))


@router.put("/api/replay", dependencies=CONTROL, response_model=ReplayStatus)
async def set_replay_speed(body: ReplaySpeed, rt: RuntimeDep) -> ReplayStatus:
    return ReplayStatus.model_validate(rt.set_replay_speed(body.speed))


@router.post("/api/replay/seek", dependencies=CONTROL, response_model=ReplayStatus)
async def seek_replay(body: ReplaySeek, rt: RuntimeDep) -> ReplayStatus:
    return ReplayStatus.model_validate(rt.seek_replay(body.position_s))


@router.post("/api/replay/{command}", dependencies=CONTROL, response_model=ReplayStatus)
async def replay_command(command: Literal["pause", "resume", "stop"],
                         rt: RuntimeDep) -> ReplayStatus:
    return ReplayStatus.model_validate(await rt.replay_command(command))
