"""The live dashboard in a real browser: Debian's headless Chromium driven by Playwright.

A small live fleet (`tclfleet fleet run --dashboard`, real agents over Zenoh) is watched from its
printed URL. While it runs, the page's membership count and P_agg are read every ~0.7 s; after the
run, each reading must equal a sample the history recorded no more than 2 s before it was read.
The nemesis window must appear on the page once the nemesis fires, the checker verdicts once the
checkers ran, and a screenshot is saved into the run folder (the report links it). The page is also
checked to load nothing from outside its own server, and the replay of the finished run to serve
its timeline. Never skipped: without Chromium (`make test` installs it) this fails."""

from __future__ import annotations

import os
import re
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers.fleet_toml import fleet_toml

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]

SCENARIO = fleet_toml("""
name = "t_dashboard"
seed = 11
duration_s = 34
[fleet]
n = 40
hosting = "shared"
agents_per_worker = 20
topology = "ring_chords"
[[phases]]
t_s = 0
mode = "free"
[[phases]]
t_s = 8
mode = "sync"
[[phases]]
t_s = 18
mode = "desync"
[[nemesis]]
t_s = 12
fault = "links"
duration_s = 6
drop = 0.2
[checkers]
enabled = ["liveness", "command_safety"]
""")


def _browser():
    from playwright.sync_api import sync_playwright

    assert os.path.exists(CHROMIUM), "Debian's chromium is not installed (make test installs it)"
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
    return pw, browser


def _wait(page, js: str, timeout_s: float) -> None:
    """Poll ``js`` (an expression) in the page until it is true. (Playwright's wait_for_function
    evaluates its predicate with eval, which the page's Content-Security-Policy forbids.)"""
    end = time.monotonic() + timeout_s
    while not page.evaluate(js):
        assert time.monotonic() < end, f"timed out waiting for {js}"
        time.sleep(0.1)


def _history_samples(db: Path) -> list[tuple[float, int, float]]:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as c:
        return [(ts, n, p) for ts, n, p in c.execute("SELECT ts, n_live, p_kW FROM p_agg WHERE ts IS NOT NULL ORDER BY ts")]


@pytest.mark.slow
def test_live_dashboard_in_chromium(tmp_path):
    scen = tmp_path / "t_dashboard.toml"
    scen.write_text(SCENARIO)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "fleet", "run", str(scen), "-o", str(out),
                             "--no-progress", "--dashboard", "--linger", "8"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []
    url_box: list[str] = []

    def pump():
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"dashboard: (http://127\.0\.0\.1:\d+/\?token=\S+)", line)
            if m and not url_box:
                url_box.append(m.group(1))
    threading.Thread(target=pump, daemon=True).start()
    pw = browser = None
    try:
        end = time.monotonic() + 60
        while not url_box:
            assert proc.poll() is None, "".join(lines)
            assert time.monotonic() < end, "no dashboard URL printed:\n" + "".join(lines)
            time.sleep(0.1)
        url = url_box[0]
        pw, browser = _browser()
        page = browser.new_page(viewport={"width": 1400, "height": 1100})
        outside: list[str] = []
        origin = url.split("/?")[0]
        page.on("request", lambda r: None if r.url.startswith(origin) or r.url.startswith("data:") else outside.append(r.url))
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        _wait(page, "document.getElementById('mode-badge').textContent === 'LIVE'", 20)
        meta = page.evaluate("fetch('/api/meta').then(r => r.json())")
        folder = Path(meta["info"]["run_folder"])      # where the run writes while it runs
        # wait for the fleet (t ≥ 0: the run has started) and read the page while it runs
        _wait(page, "Number(document.getElementById('stats').dataset.t) > 1", 120)
        readings = []
        fault_seen_at = None
        shot = folder / "dashboard.png"
        while proc.poll() is None:
            live = page.text_content("#live")
            p = page.text_content("#pagg")
            t_page = float(page.get_attribute("#stats", "data-t") or "nan")
            readings.append((time.time(), int(live), float(p), t_page))
            if fault_seen_at is None and page.locator(".nemesis-window[data-fault='links']").count():
                fault_seen_at = t_page
            if t_page > 22 and not shot.exists():
                page.screenshot(path=str(shot), full_page=True)
            if t_page >= 31:   # the run lasts 34 s: stop reading before its processes are stopped
                break
            time.sleep(0.7)
        # the checkers' verdicts reach the page once they ran (the run lingers 8 s after its report)
        page.wait_for_selector("#verdicts tr[data-checker='liveness']", timeout=120_000)
        verdicts = page.eval_on_selector_all("#verdicts tr", "rows => rows.map(r => [r.dataset.checker, r.dataset.passed])")
        assert ("liveness", "true") in [tuple(v) for v in verdicts], verdicts
        grid_px = page.evaluate("document.getElementById('grid').width * document.getElementById('grid').height")
        assert grid_px >= 40
        assert not outside, f"the page loaded from outside its server: {outside}"
        assert not errors, errors
    finally:
        if browser is not None:
            browser.close()
            pw.stop()
        try:
            proc.wait(timeout=180)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    log = "".join(lines)
    assert proc.returncode == 0, log
    db = out / "history.sqlite"
    samples = _history_samples(db)
    # every reading equals a sample recorded no more than 2 s before it was read
    assert len(readings) >= 15, readings
    late = []
    for wall, live, p, t_page in readings:
        ok = any(wall - 2.0 <= ts <= wall and n == live and abs(pk - p) <= 0.05 + 1e-9 for ts, n, pk in samples)
        if not ok:
            late.append((round(wall, 2), live, p, t_page))
    assert not late, f"{len(late)} of {len(readings)} readings match no history sample within 2 s: {late[:5]}"
    assert {r[1] for r in readings} == {40}, "every agent stays live in this run"
    assert max(r[2] for r in readings) > 0
    # the nemesis window appeared once it fired (links at t = 12 s; the page reads every 0.7 s)
    assert fault_seen_at is not None and 12 <= fault_seen_at <= 15, fault_seen_at
    # the screenshot went into the run folder, and the report links it
    assert (out / "dashboard.png").stat().st_size > 10_000
    assert "dashboard.png" in (out / "report.md").read_text()


def test_replay_serves_the_recorded_timeline(tmp_path):
    """`tclfleet dashboard RUN` on a store written here: the page gets every frame and its slider moves."""
    from coordinator.store import TelemetryStore
    from edge_agent import wire
    from tclfleet.fleet.history import History

    h = History(tmp_path / "history.sqlite", t0=1000.0, name="replayed")
    h.meta("t0", 1000.0)
    h.meta("agents", {f"a{i}": {"fleet": "rf", "Ts": 24.0, "delta": 2.0} for i in range(3)})
    for k in range(20):
        ts = 1000.0 + 0.5 * k
        for i in range(3):
            if k == 0:
                h.membership(f"a{i}", "join", ts=ts)
            fr = wire.encode_telemetry({
                "src": f"a{i}", "ts": ts, "t": ts - 1000, "s": (k + i) % 2, "T": 24.0 + 0.1 * i, "f": 0.003,
                "fnat": 0.003, "P": 2.0, "mode": "desync", "alpha": 2.0, "slot": i, "guard": 0, "ovr": 0,
                "cons": {"y": 0.003, "z": 1.0, "r": 1, "D": 2, "est": 0.003}, "cnt": {"cmd_applied": k}, "duty": 0.5,
                "dnat": 0.5, "Prated": 2.0, "lock": 0, "offer": [0.0, 0.0], "E": 0.0})
            h.telemetry(fr, ts=ts)
        h.sample(p_agg=2.0 * sum((k + i) % 2 for i in range(3)), n_live=3, ts=ts + 0.01)
    h.event("fault", None, ts=1003.0, fault="links", t_s=3.0)
    h.event("heal", None, ts=1006.0, fault="links", t_s=3.0)
    h.close()
    (tmp_path / "verdicts.json").write_text('{"passed": false, "verdicts": [{"name": "consensus", "passed": false, '
                                            '"summary": "2 agents off"}]}')
    with TelemetryStore(tmp_path / "history.sqlite", readonly=True) as st:
        assert st.counts(st.run()["id"])["telemetry"] == 60
    proc = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "dashboard", str(tmp_path), "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    pw = browser = None
    try:
        line = proc.stdout.readline()
        m = re.search(r"dashboard: (\S+)", line)
        assert m, line
        pw, browser = _browser()
        page = browser.new_page()
        page.goto(m.group(1))
        _wait(page, "document.getElementById('mode-badge').textContent === 'REPLAY'", 20)
        n = int(page.get_attribute("#slider", "max"))
        assert n >= 19
        assert page.text_content("#live") == "3"
        assert page.locator(".nemesis-window[data-fault='links'][data-end]").count() == 1
        assert page.get_attribute("#verdicts tr[data-checker='consensus']", "data-passed") == "false"
        # the frame at t = 3 s holds what was recorded before it: sample k = 5, ON where (5 + i) is odd: two of three
        page.fill("#slider", "6")
        page.dispatch_event("#slider", "input")
        assert float(page.text_content("#t")) == pytest.approx(3.0, abs=0.01)
        assert float(page.text_content("#pagg")) == pytest.approx(4.0)
        # without the token nothing but /healthz answers
        base = m.group(1).split("/?")[0]
        import urllib.error
        import urllib.request

        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/api/meta", timeout=5)
        assert e.value.code == 403
        assert urllib.request.urlopen(base + "/healthz", timeout=5).read() == b"ok\n"
    finally:
        if browser is not None:
            browser.close()
            pw.stop()
        proc.terminate()
        proc.wait(timeout=20)
