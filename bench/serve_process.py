"""A `formation-gcs serve` subprocess for the benchmarks that drive the service from outside."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path


@contextlib.contextmanager
def serve_process(cmd: Sequence[str], log_path: Path, cwd: str | Path | None = None,
                  env: Mapping[str, str] | None = None) -> Iterator[subprocess.Popen[bytes]]:
    """Run ``cmd`` with its output in ``log_path``; on an error the log's tail is printed (what
    the service said is what explains a failed run); always stopped, killed if it hangs."""
    with log_path.open("w") as log:
        proc = subprocess.Popen(list(cmd), cwd=cwd, env=dict(env) if env is not None else None,
                                stdout=log, stderr=log)
        try:
            yield proc
        except BaseException:
            print(log_path.read_text()[-3000:], file=sys.stderr)
            raise
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
