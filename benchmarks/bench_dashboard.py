"""Does the dashboard keep up with 10,000 agents? The page in Debian's headless Chromium, measured
against the same page at 300 agents in the same run.

    .venv/bin/python benchmarks/bench_dashboard.py [--agents 300 10000] [--seconds 20] [--rate-hz 1]

For each fleet size a :class:`tclfleet.dashboard.board.Board` is fed synthetic telemetry records
(the intake's record format: every agent at ``--rate-hz``, switching on its own cycle, plus a P_agg
sample every 0.5 s) by a feeder thread, served by a live
:class:`tclfleet.dashboard.server.DashboardServer`, and watched by a real page for ``--seconds``.
Measured:

* server: µs per record fed, ms per frame taken (``Board.tick``: every agent's state into one frame),
  bytes per pushed message;
* page (``window.tclfleetPerf``): messages taken per message sent (1.0 = it keeps up), draws per
  second, ms per draw (numbers, four charts, the LED grid), p50 and p99.

The ratio rows compare 10,000 agents with 300 (the demo's size). Results print and go to
``benchmarks/results/dashboard.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tclfleet.dashboard.board import Board  # noqa: E402
from tclfleet.dashboard.server import DashboardServer, dumps  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]


def feeder(board: Board, n: int, rate_hz: float, stop: threading.Event, cost: list[float]) -> None:
    """Telemetry of ``n`` agents at ``rate_hz`` each (spread over the second), P_agg every 0.5 s."""
    period = 1.0 / rate_hz
    t_start = time.time()
    k = 0
    next_sample = time.monotonic()
    for i in range(n):
        board.feed("membership", {"ts": t_start, "agent": f"a{i}", "event": "join"})
    while not stop.is_set():
        now = time.time()
        t = now - t_start
        batch = max(1, int(n * rate_hz * 0.05))    # 50 ms of frames at a time
        t0 = time.perf_counter()
        p = 0.0
        for _ in range(batch):
            i = k % n
            k += 1
            s = int((t * 0.05 + i / n) % 1.0 < 0.45)
            p += 1.66 * s
            board.feed("telemetry", {"ts": now, "frame": {
                "src": f"a{i}", "s": s, "T": 26.0 + (i % 30) / 10, "f": 0.003 * (1 + 1e-3 * ((i * 7919) % 13) / (1 + t)),
                "P": 1.66 * s, "mode": "desync", "dnat": 0.45, "Prated": 1.66, "cnt": {"cmd_applied": int(t)}}})
        cost.append((time.perf_counter() - t0) / batch)
        if time.monotonic() >= next_sample:
            next_sample += 0.5
            board.feed("sample", {"ts": now, "p_agg": 1.66 * 0.45 * n, "n_live": n, "n_reporting": n})
        stop.wait(max(0.0, batch * period / n - (time.perf_counter() - t0)))


def measure(n: int, seconds: float, rate_hz: float) -> dict:
    from playwright.sync_api import sync_playwright

    board = Board("bench", agents=[f"a{i}" for i in range(n)], comfort=(25.5, 28.5))
    board.t0 = time.time()
    stop = threading.Event()
    cost: list[float] = []
    th = threading.Thread(target=feeder, args=(board, n, rate_hz, stop, cost), daemon=True)
    th.start()
    tick_ms: list[float] = []
    orig_tick = board.tick

    def timed_tick():
        t0 = time.perf_counter()
        fr = orig_tick()
        tick_ms.append(1e3 * (time.perf_counter() - t0))
        return fr
    board.tick = timed_tick
    server = DashboardServer(board).start()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(server.url)
            end = time.monotonic() + 20
            while not page.evaluate("window.tclfleetPerf.messages > 0"):
                assert time.monotonic() < end, "the page got no frame"
                time.sleep(0.1)
            sent0, perf0 = server.sent, page.evaluate("({...window.tclfleetPerf, drawMs: []})")
            page.evaluate("window.tclfleetPerf.drawMs = []")
            time.sleep(seconds)
            perf = page.evaluate("window.tclfleetPerf")
            sent = server.sent - sent0
            browser.close()
    finally:
        server.stop()
        stop.set()
        th.join(5)
    draws = sorted(perf["drawMs"])
    msg = dumps({"frame": board.frame(), "events": []})
    return {"agents": n, "seconds": seconds, "telemetry_per_s": n * rate_hz,
            "feed_us_per_record": round(1e6 * statistics.median(cost), 2),
            "tick_ms_p50": round(statistics.median(tick_ms), 2), "tick_ms_p99": round(_pct(sorted(tick_ms), 99), 2),
            "message_bytes": len(msg), "messages_sent": sent,
            "messages_taken_per_sent": round((perf["messages"] - perf0["messages"]) / max(sent, 1), 3),
            "draws_per_s": round(len(draws) / seconds, 2),
            "draw_ms_p50": round(statistics.median(draws), 2) if draws else None,
            "draw_ms_p99": round(_pct(draws, 99), 2) if draws else None}


def _pct(xs: list[float], q: float) -> float:
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))] if xs else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[300, 10_000])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=1.0, help="telemetry frames per agent per second")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "dashboard.json"))
    args = ap.parse_args()
    load = os.getloadavg()
    rows = []
    for n in args.agents:
        r = measure(n, args.seconds, args.rate_hz)
        rows.append(r)
        print(json.dumps(r))
    ratio = None
    if len(rows) >= 2:
        a, b = rows[0], rows[-1]
        ratio = {"agents": [a["agents"], b["agents"]],
                 "draw_ms_p50": round(b["draw_ms_p50"] / a["draw_ms_p50"], 2) if a["draw_ms_p50"] else None,
                 "tick_ms_p50": round(b["tick_ms_p50"] / a["tick_ms_p50"], 2) if a["tick_ms_p50"] else None,
                 "message_bytes": round(b["message_bytes"] / a["message_bytes"], 2)}
        print("ratio", json.dumps(ratio))
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    out = {"benchmark": "dashboard", "commit": commit, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
           "loadavg": load, "loaded": load[0] > (os.cpu_count() or 1), "python": platform.python_version(),
           "rate_hz": args.rate_hz, "rows": rows, "ratio": ratio}
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
