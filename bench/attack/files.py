"""File attacks (item 8): replays of files that are no telemetry log, with an idle mission."""

from __future__ import annotations

import asyncio
import json
import os
import random
import sys
import tempfile

from bench.attack.common import (
    ROOT,
    AttackBase,
    Row,
    env,
)


class FileAttacks(AttackBase):
    async def item8(self) -> list[Row]:
        rng = random.Random(8)
        (self.record_dir / "random.tlog").write_bytes(rng.randbytes(100_000))
        (self.record_dir / "text.tlog").write_text("this is not a telemetry log\n" * 200)
        (self.record_dir / "empty.tlog").write_bytes(b"")
        rows = []
        for name in ("random.tlog", "text.tlog", "empty.tlog"):
            r = await self.c.post("/api/replay", json={"name": name})
            if r.status_code == 200:
                await self.c.post("/api/replay/stop")
            try:
                reason = r.json()["detail"]
            except (ValueError, KeyError):
                reason = r.text[:120]
            if isinstance(reason, list) and reason and isinstance(reason[0], dict):
                reason = reason[0].get("msg", reason[0])
            reason = reason[:150] if isinstance(reason, str) else json.dumps(reason)[:150]
            rows.append(Row(8, f"POST /api/replay of {name}", "1",
                            f"{r.status_code}: {reason}", f"status {r.status_code}",
                            r.status_code == 422))
        # a second service on the same HTTP port: must fail without leaving files
        with tempfile.TemporaryDirectory() as rec2:
            cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(self.http_port),
                   "--connect", "udpin://127.0.0.1:0", "--record-dir", rec2]
            p = await asyncio.create_subprocess_exec(
                *cmd, cwd=ROOT, env=env(), stdout=asyncio.subprocess.DEVNULL,
                stderr=asyncio.subprocess.PIPE)
            try:
                _, err = await asyncio.wait_for(p.communicate(), 40)
                rc: int | str | None = p.returncode
            except TimeoutError:
                p.kill()
                await p.wait()
                rc, err = "still running after 40 s (killed)", b""
            files = sorted(os.listdir(rec2))
            last = err.decode(errors="replace").strip().splitlines()[-1:] or [""]
            rows.append(Row(8, f"second serve on busy port {self.http_port}", "1 start",
                            f"exit {rc}: {last[0][:110]}",
                            f"{len(files)} files in --record-dir {files or ''}",
                            not files and rc not in (0, None)))
        return rows
