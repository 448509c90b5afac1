"""A live fleet run scraped over OpenMetrics while it runs, then its logs and report.html.

One small run (20 agents in one shared worker, ~20 s) checks what an operator sees: the exporter
agrees with the fleet (live agents = n, P_agg a whole number of ON devices, commands verified),
the child processes and the harness wrote JSON lines (INFO reaches the files), and report.html is
self-contained."""

from __future__ import annotations

import json
import math
import re
import threading
import time
import tomllib
import urllib.request

import pytest
from helpers.fleet_toml import fleet_toml
from helpers.zenoh_net import free_port
from prometheus_client.openmetrics.parser import text_string_to_metric_families

from tclfleet.cli import main
from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario

pytestmark = pytest.mark.net

N, P = 20, 1.66
SCENARIO = fleet_toml(f"""
name = "t_operator"
seed = 3
duration_s = 20
[fleet]
n = {N}
hosting = "shared"
agents_per_worker = {N}
[[phases]]
t_s = 0
mode = "desync"
[checkers]
enabled = ["liveness", "comfort"]   # comfort draws a plot: report.html embeds it
""", law=None, tcl={"P": P})


def scrape(url: str) -> tuple[str, dict]:
    req = urllib.request.Request(url, headers={"Accept": "application/openmetrics-text; version=1.0.0"})
    with urllib.request.urlopen(req, timeout=5) as r:
        body = r.read().decode()
        assert "application/openmetrics-text" in r.headers["Content-Type"]
    samples = {}
    for fam in text_string_to_metric_families(body):
        for s in fam.samples:
            samples[(s.name, tuple(sorted((k, v) for k, v in s.labels.items() if k != "fleet")))] = s.value
    return body, samples


@pytest.mark.slow
def test_scrape_during_a_live_run_then_logs_and_html(tmp_path):
    sc = parse_fleet_scenario(tomllib.loads(SCENARIO))
    port = free_port()
    url = f"http://127.0.0.1:{port}/metrics"
    result: dict = {}

    def run():
        try:
            result["ok"], result["out"] = run_fleet(sc, tmp_path / "run", progress=False, metrics_port=port)
        except BaseException as e:  # surfaced by the main thread
            result["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    good = None
    end = time.monotonic() + 150
    while time.monotonic() < end and t.is_alive() and good is None:
        try:
            body, m = scrape(url)
        except OSError:
            time.sleep(0.5)
            continue
        if m.get(("tclfleet_live_agents", ())) == N and m.get(("tclfleet_commands_sent_total", ()), 0) > 0 \
                and m.get(("tclfleet_reporting_agents", ())) == N and m.get(("tclfleet_p_agg_kw", ()), 0) > 0:
            good = body, m
        else:
            time.sleep(0.5)
    t.join(180)
    assert not t.is_alive() and "error" not in result, result.get("error")
    assert good is not None, "the exporter never showed the whole fleet with commands sent"
    body, m = good
    assert body.rstrip().endswith("# EOF")
    p = m[("tclfleet_p_agg_kw", ())]
    on = p / P                                   # every device draws P when ON: a whole number of them
    assert abs(on - round(on)) < 1e-6 and 1 <= round(on) <= N
    spread = m[("tclfleet_consensus_spread", ())]
    assert 0 <= spread < 0.2 and math.isfinite(m[("tclfleet_frequency_mean_hz", ())])
    # the first scrape showing the whole fleet can come before any agent applied the first command
    # (still free); a family with no agents in a mode has no sample for it
    by_mode = {mode: m.get(("tclfleet_agents_by_mode", (("mode", mode),)), 0) for mode in ("desync", "free")}
    assert sum(by_mode.values()) == N, by_mode
    assert m[("tclfleet_exporter_errors_total", ())] == 0
    # the exporter is gone with the run
    try:
        scrape(url)
        raise AssertionError("metrics endpoint still up after the run")
    except OSError:
        pass

    out = result["out"]
    logs = out / "logs"
    harness = [json.loads(x) for x in (logs / "harness.jsonl").read_text().splitlines()]
    assert any(r["message"].startswith("fleet up") and r["level"] == "INFO" and r["live"] == N for r in harness)
    assert all({"ts", "level", "logger", "message", "process", "pid"} <= r.keys() for r in harness)
    coord = [json.loads(x) for x in (logs / "coordinator.jsonl").read_text().splitlines()]
    assert any(r["message"].startswith("coordinator up") and r["process"] == "coordinator" for r in coord)
    workers = [json.loads(x) for x in (logs / "w0.jsonl").read_text().splitlines()]
    assert any(r["message"] == f"worker up: {N} agents" and r["process"] == "w0" for r in workers)

    page = (out / "report.html").read_text()
    verdict = "PASS" if result["ok"] else "FAIL"
    assert f"<h1>Fleet run <code>t_operator</code> — {verdict}</h1>" in page
    assert re.search(r"<td>liveness</td>\s*<td>(pass|<strong>FAIL</strong>)</td>", page) and "<td>comfort</td>" in page
    assert not re.search(r"""(?:src|href)\s*=\s*["']?(?:https?:)?//""", page)
    srcs = re.findall(r'<img[^>]*src="([^"]*)"', page)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)

    # `tclfleet fleet report RUN` rewrites both pages; a dashboard screenshot gets its section
    (out / "dashboard.png").write_bytes((out / "check_comfort.png").read_bytes())
    assert main(["fleet", "report", str(out)]) == (0 if result["ok"] else 1)
    assert "## Dashboard\n\n![dashboard](dashboard.png)" in (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    assert '<h2>Dashboard</h2>\n<figure><img alt="dashboard" src="data:image/png;base64,' in page


def test_fleet_run_on_a_metrics_port_in_use_exits_2_and_leaves_nothing(tmp_path):
    import socket
    import subprocess
    import sys

    (tmp_path / "sc.toml").write_text(SCENARIO)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "fleet", "run", str(tmp_path / "sc.toml"), "-o",
                            str(tmp_path / "run"), "--metrics-port", str(busy.getsockname()[1])],
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--metrics-port" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()
