"""``tclfleet coordinator --metrics-port``: a real coordinator process over real agents, scraped."""

from __future__ import annotations

import math
import queue
import socket
import subprocess
import sys
import threading
import time
import urllib.request

import pytest
from helpers.zenoh_net import client_factory
from prometheus_client.openmetrics.parser import text_string_to_metric_families

from coordinator.service_cli import settings
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key, save_key
from edge_agent.worker import Worker
from tclbase.errors import UsageError
from tclbase.schema.coordinator import CoordinatorFile, CoordinatorTable
from tclfleet.cli import build_parser
from tclfleet.deploy.coordfile import render

EXE = [sys.executable, "-m", "tclfleet.cli", "coordinator"]


def metrics(url: str) -> tuple[str, dict]:
    req = urllib.request.Request(url, headers={"Accept": "application/openmetrics-text"})
    with urllib.request.urlopen(req, timeout=5) as r:
        body = r.read().decode()
    out = {}
    for fam in text_string_to_metric_families(body):
        for s in fam.samples:
            out[(s.name, tuple(sorted((k, v) for k, v in s.labels.items() if k != "fleet")))] = s.value
    return body, out


def test_coordinator_serves_openmetrics_of_its_fleet(fresh_router, tmp_path):
    ep = fresh_router
    save_key(generate_key(kid="k1"), tmp_path / "fleet.key")
    proc = subprocess.Popen(EXE + ["--fleet", "om", "--command-key", str(tmp_path / "fleet.key"), "--connect", ep,
                                   "--speedup", "50", "--ttl", "5", "--resign", "1", "--store", str(tmp_path / "s.db"),
                                   "--duration", "60", "--metrics-port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    w = Worker(client_factory(ep), session_mode="shared").start()
    try:
        url = None
        end = time.monotonic() + 30
        while url is None and time.monotonic() < end:
            try:
                line = lines.get(timeout=1)
            except queue.Empty:
                continue
            if line.startswith("metrics: "):
                url = line.split()[1]
        assert url and url.startswith("http://127.0.0.1:") and url.endswith("/metrics")
        for i in range(5):
            w.add_agent(AgentConfig(id=f"x{i}", fleet="om", neighbours=[f"x{(i + 1) % 5}", f"x{(i - 1) % 5}"],
                                    f=0.003 + 1e-5 * i, d=0.45, speedup=50.0, telemetry_hz=4.0,
                                    command_key_file=str(tmp_path / "fleet.key")))
        m: dict = {}
        end = time.monotonic() + 40
        while time.monotonic() < end:
            body, m = metrics(url)
            if m.get(("tclfleet_live_agents", ())) == 5 and m.get(("tclfleet_commands_applied_total", ()), 0) >= 5 \
                    and m.get(("tclfleet_agents_by_mode", (("mode", "desync"),))) == 5:
                break
            time.sleep(0.5)
        assert m[("tclfleet_live_agents", ())] == 5, m
        assert m[("tclfleet_commands_applied_total", ())] >= 5
        assert m[("tclfleet_commands_sent_total", ())] >= 1
        assert math.isclose(m[("tclfleet_alpha_rad", ())], 2 * math.pi / 5)
        assert m[("tclfleet_agents_by_mode", (("mode", "desync"),))] == 5
        assert 0 <= m[("tclfleet_p_agg_kw", ())] <= 5 * 1.66 + 1e-9
        assert body.rstrip().endswith("# EOF")
        proc.terminate()
        proc.wait(30)
    finally:
        w.stop()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0


def test_metrics_flags_and_file_fields_are_checked(tmp_path):
    save_key(generate_key(kid="k"), tmp_path / "k.key")
    base = EXE + ["--fleet", "f", "--command-key", str(tmp_path / "k.key"), "--connect", "tcp/127.0.0.1:1",
                  "--store", str(tmp_path / "s.db"), "--duration", "1"]
    r = subprocess.run(base + ["--metrics-port", "70000"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--metrics-port" in r.stderr
    with socket.socket() as busy:        # a port someone else holds: exit 2 naming the flag, not a traceback
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        r = subprocess.run(base + ["--metrics-port", str(busy.getsockname()[1])], capture_output=True, text=True,
                           timeout=60)
    assert r.returncode == 2 and "--metrics-port" in r.stderr and "Traceback" not in r.stderr
    # [coordinator] metrics_port / metrics_addr from the file; a flag overrides the file
    cfg = tmp_path / "c.toml"
    cfg.write_text('[coordinator]\nfleet = "f"\nkey = "k.key"\nmetrics_port = 9464\nmetrics_addr = "127.0.0.2"\n')
    p = build_parser()
    out = settings(p.parse_args(["coordinator", "--config", str(cfg)]))
    assert (out.metrics_port, out.metrics_addr) == (9464, "127.0.0.2")
    out = settings(p.parse_args(["coordinator", "--config", str(cfg), "--metrics-port", "0"]))
    assert (out.metrics_port, out.metrics_addr) == (0, "127.0.0.2")
    out = settings(p.parse_args(["coordinator", "--fleet", "f", "--command-key", "k"]))
    assert (out.metrics_port, out.metrics_addr) == (None, "127.0.0.1")
    cfg.write_text('[coordinator]\nfleet = "f"\nkey = "k.key"\nmetrics_port = 65536\n')
    with pytest.raises(UsageError, match="metrics_port"):
        settings(p.parse_args(["coordinator", "--config", str(cfg)]))
    # deploy writes the field back as the integer it is (render re-reads what it writes, strictly)
    text = render(CoordinatorFile(coordinator=CoordinatorTable(fleet="f", metrics_port=9464)), "h")
    assert "\nmetrics_port = 9464 " in text
