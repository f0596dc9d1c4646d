"""Dashboard bench: frame rate with a 32-drone feed at 10 Hz, and JS heap over a long run.

    python -m bench.dashboard [--minutes 10 | --quick] [--drones 32] [--source auto|service|fake]

Frame rate: requestAnimationFrame callbacks per second over --fps-seconds (default 20) in
headless Debian Chromium, twice — as the page normally runs (draws when a frame or the view
changed) and with ``?redraw=always`` (map, altitude view and plots redrawn on every animation
frame, so the rate is bounded by the full drawing cost). The page's own draw-time ring gives the
milliseconds per draw.

Memory: CDP ``Performance.getMetrics`` JSHeapUsedSize (after ``HeapProfiler.collectGarbage``, so
it measures what is retained) and the DOM node count, sampled every 30 s for --minutes; the
report gives first vs last and the least-squares slope.

Feed: ``--source service`` runs ``formation-gcs serve --stub N --scenario S`` (``--scenario``,
default case2; ``--controller`` / ``--engine`` / ``--workers`` are passed on) and starts the
mission (plans and obstacles from the real controller); ``fake`` serves the real app over the
synthetic fleet of tests/fake_station.py (N drones with MPC-length plans and three obstacles at
the tick rate); ``auto`` tries the service and falls back to the fake, saying so.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
from playwright.sync_api import TimeoutError as PlaywrightTimeout

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
import web_support as ws  # noqa: E402  (test helpers double as the bench harness)

WARMUP_S = 20.0
RAF_COUNT_JS = """(seconds) => new Promise((resolve) => {
  let n = 0;
  const t0 = performance.now();
  const draws0 = window.gcs.stats.draws;
  const frames0 = window.gcs.stats.wsFrames;
  function tick(t) {
    n++;
    if (t - t0 < seconds * 1000) requestAnimationFrame(tick);
    else {
      const ring = window.gcs.stats.drawMs;
      const ms = [];
      for (let i = 0; i < ring.length; i++) ms.push(ring.get(i, 0));
      resolve({frames: n, elapsed_s: (t - t0) / 1000, draws: window.gcs.stats.draws - draws0,
               ws_frames: window.gcs.stats.wsFrames - frames0, draw_ms: ms,
               drones: window.gcs.store.vehicles.size,
               plans: Object.keys(window.gcs.store.plans).length,
               obstacles: window.gcs.store.obstacles.length});
    }
  }
  requestAnimationFrame(tick);
})"""


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))
    return ordered[k]


def slope_per_minute(samples: list[tuple[float, float]]) -> float:
    """Least-squares slope of (seconds, value) in value per minute."""
    if len(samples) < 2:
        return 0.0
    ts = [t for t, _ in samples]
    vs = [v for _, v in samples]
    mt, mv = statistics.fmean(ts), statistics.fmean(vs)
    den = sum((t - mt) ** 2 for t in ts)
    return (
        0.0
        if den == 0
        else 60.0 * sum((t - mt) * (v - mv) for t, v in zip(ts, vs, strict=True)) / den
    )


def theil_sen_per_minute(samples: list[tuple[float, float]]) -> float:
    """Median of pairwise slopes, value per minute: one late GC does not tilt it."""
    slopes = [
        (v2 - v1) / (t2 - t1)
        for k, (t1, v1) in enumerate(samples)
        for t2, v2 in samples[k + 1 :]
        if t2 > t1
    ]
    return 60.0 * statistics.median(slopes) if slopes else 0.0


def start_feed(source: str, drones: int, log_dir: Path, scenario: str = "case2",
               serve_args: list[str] | None = None) -> tuple[ws.Served, str]:
    if source in ("auto", "service"):
        why = ws.service_has_serve()
        if why is None:
            try:
                served = ws.start_service(log_dir, stubs=drones, scenario=scenario,
                                          time_scale=1.0, extra=serve_args,
                                          timeout_s=180.0 + 2.0 * drones)
                r = httpx.post(served.base_url + "/api/mission/start", timeout=10)
                note = (
                    ""
                    if r.status_code == 200
                    else f" (mission start: HTTP {r.status_code} {r.text[:120]})"
                )
                how = " ".join(serve_args or [])
                return served, (f"real service, {drones} stub vehicles, scenario {scenario}"
                                f"{' ' + how if how else ''}{note}")
            except RuntimeError as exc:
                why = str(exc)[-400:]
        if source == "service":
            raise SystemExit(f"cannot run the real service: {why}")
        first = why.splitlines()[0] if why else "?"
        print(f"note: real service not used ({first}); synthetic feed instead")
    served = ws.start_fake(log_dir, count=drones, tick_hz=10.0, spacing=3.0)
    httpx.post(served.base_url + "/api/mission/start", timeout=10).raise_for_status()
    return (
        served,
        f"real app over a synthetic fleet (tests/fake_station.py), {drones} drones, 10 Hz",
    )


def measure_fps(browser: Any, url: str, seconds: float, drones: int) -> dict[str, Any]:
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    try:
        page.goto(url)
        page.wait_for_function(
            f"window.gcs && window.gcs.store.vehicles.size >= {drones}", timeout=60000
        )
        # the real controller sends plans only on solved ticks: give them a minute to appear
        with contextlib.suppress(PlaywrightTimeout):
            page.wait_for_function(
                f"Object.keys(window.gcs.store.plans).length >= {drones}", timeout=60000
            )
        page.wait_for_timeout(2000)  # let the first fit and trails settle
        r = page.evaluate(RAF_COUNT_JS, seconds)
        r["max_plans_seen"] = page.evaluate("window.gcs.stats.maxPlans")
    finally:
        page.close()
    ms = r.pop("draw_ms")
    r["fps"] = r["frames"] / r["elapsed_s"]
    r["ws_hz"] = r["ws_frames"] / r["elapsed_s"]
    r["draws_per_s"] = r["draws"] / r["elapsed_s"]
    r["draw_ms_median"] = percentile(ms, 0.5)
    r["draw_ms_p95"] = percentile(ms, 0.95)
    return r


def measure_memory(
    browser: Any, url: str, minutes: float, drones: int, every_s: float = 30.0
) -> dict[str, Any]:
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    cdp = page.context.new_cdp_session(page)
    cdp.send("Performance.enable")
    samples: list[dict[str, float]] = []
    try:
        page.goto(url)
        page.wait_for_function(
            f"window.gcs && window.gcs.store.vehicles.size >= {drones}", timeout=60000
        )
        page.wait_for_function(
            f"document.querySelectorAll('#fleet-table tbody tr').length >= {drones}", timeout=60000
        )
        # warm-up: the page's fixed structures (table rows, rings, caches) exist before sample 0
        page.wait_for_timeout(WARMUP_S * 1000)
        t0 = time.monotonic()
        end = t0 + minutes * 60.0
        while True:
            cdp.send("HeapProfiler.collectGarbage")
            metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
            t = time.monotonic() - t0
            samples.append(
                {
                    "t_s": round(t, 1),
                    "js_heap_used_bytes": metrics["JSHeapUsedSize"],
                    "dom_nodes": metrics.get("Nodes", float("nan")),
                }
            )
            print(
                f"  t {t:6.0f} s  heap {metrics['JSHeapUsedSize'] / 1e6:7.2f} MB  "
                f"nodes {metrics.get('Nodes', 0):.0f}",
                flush=True,
            )
            if time.monotonic() >= end:
                break
            page.wait_for_timeout(min(every_s, max(0.0, end - time.monotonic())) * 1000)
        ws_frames = page.evaluate("window.gcs.stats.wsFrames")
    finally:
        page.close()
    heap = [(s["t_s"], s["js_heap_used_bytes"]) for s in samples]
    nodes = [(s["t_s"], s["dom_nodes"]) for s in samples]
    return {
        "minutes": minutes,
        "samples": samples,
        "ws_frames": ws_frames,
        "heap_first_bytes": heap[0][1],
        "heap_last_bytes": heap[-1][1],
        "heap_slope_bytes_per_min": slope_per_minute(heap),
        "heap_theil_sen_bytes_per_min": theil_sen_per_minute(heap),
        "heap_median_bytes": statistics.median(v for _, v in heap),
        "nodes_first": nodes[0][1],
        "nodes_last": nodes[-1][1],
        "nodes_slope_per_min": slope_per_minute(nodes),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="memory run length (default 10)")
    p.add_argument("--quick", action="store_true", help="1-minute memory run")
    p.add_argument("--fps-seconds", type=float, default=20.0)
    p.add_argument("--drones", type=int, default=32)
    p.add_argument("--source", choices=["auto", "service", "fake"], default="auto")
    p.add_argument("--scenario", default="case2",
                   help="--source service: the scenario flown (default case2; swarm64 with "
                        "--drones 64 --controller distributed for the scale target)")
    p.add_argument("--controller", choices=["centralized", "distributed"], default=None)
    p.add_argument("--engine", choices=["local", "process", "ray"], default=None)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "dashboard.json")
    args = p.parse_args(argv)
    minutes = 1.0 if args.quick else args.minutes
    if not ws.CHROMIUM.exists():
        raise SystemExit(
            "Debian chromium is required at /usr/bin/chromium (apt-get install chromium)"
        )

    with tempfile.TemporaryDirectory(prefix="bench-dashboard-") as tmp:
        serve_args = [
            *(["--controller", args.controller] if args.controller else []),
            *(["--engine", args.engine] if args.engine else []),
            *(["--workers", str(args.workers)] if args.workers else []),
        ]
        served, feed = start_feed(args.source, args.drones, Path(tmp), args.scenario, serve_args)
        try:
            print(f"feed: {feed}")
            with ws.chromium_browser() as browser:
                normal = measure_fps(browser, served.base_url + "/", args.fps_seconds, args.drones)
                forced = measure_fps(
                    browser, served.base_url + "/?redraw=always", args.fps_seconds, args.drones
                )
                for name, r in (("draw on data", normal), ("redraw every frame", forced)):
                    print(
                        f"{name:>19}: {r['fps']:5.1f} rAF/s, {r['draws_per_s']:5.1f} draws/s, "
                        f"draw {r['draw_ms_median']:.2f} ms median / "
                        f"{r['draw_ms_p95']:.2f} ms p95, "
                        f"WS {r['ws_hz']:.1f} Hz, {r['drones']} drones, {r['plans']} plans, "
                        f"{r['obstacles']} obstacles (max {r['max_plans_seen']} plans seen)"
                    )
                print(f"memory over {minutes:g} min (sampled every 30 s after GC):")
                mem = measure_memory(browser, served.base_url + "/", minutes, args.drones)
        finally:
            ws.stop(served)

    mb = 1e6
    print(
        f"JS heap: first {mem['heap_first_bytes'] / mb:.2f} MB, "
        f"last {mem['heap_last_bytes'] / mb:.2f} MB, "
        f"median {mem['heap_median_bytes'] / mb:.2f} MB, "
        f"slope {mem['heap_slope_bytes_per_min'] / 1e3:+.1f} kB/min least squares, "
        f"{mem['heap_theil_sen_bytes_per_min'] / 1e3:+.1f} kB/min Theil-Sen; "
        f"DOM nodes {mem['nodes_first']:.0f} -> {mem['nodes_last']:.0f} "
        f"({mem['nodes_slope_per_min']:+.2f}/min)"
    )
    result = {
        "feed": feed,
        "drones": args.drones,
        "fps_seconds": args.fps_seconds,
        "fps_draw_on_data": normal,
        "fps_redraw_every_frame": forced,
        "memory": mem,
        "chromium": str(ws.CHROMIUM),
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
