"""One fleet run: router, coordinator and agents as real processes, the nemesis, the history.

:func:`run_fleet` sets the run up (:mod:`tclfleet.fleet.runsetup`: keys, spec files), starts
everything (paced; routers, hosts and coordinator: :mod:`tclfleet.fleet.runinfra`; agents:
:mod:`tclfleet.fleet.runagents`), waits until every agent is live, runs the phase and nemesis
schedules for ``duration_s`` with a progress display, stops every process it started, then judges
the history and writes the report (:func:`judge_and_report`). Its return value says whether all
checkers passed.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

from edge_agent.fleetkeys import load_key

from .history import HISTORY_FILE, History
from .nemesis import Nemesis
from .observer import Observer
from .procs import Supervisor
from .runagents import AgentControl
from .runinfra import InfraControl
from .runsetup import provision_keys
from .scenario import FleetScenario

log = logging.getLogger("tclfleet.fleet.run")


class FleetRun(InfraControl, AgentControl):
    """One run of ``sc`` into folder ``out`` (:meth:`execute`, then always :meth:`close`).

    ``progress``: bars on stderr (terminal only) for the spawn and the run. ``metrics_port``: serve
    the run's OpenMetrics (:mod:`coordinator.openmetrics`, over the observer's intake) on
    ``127.0.0.1:PORT`` while it runs (0: a free port, :attr:`metrics_url`). The harness logs JSON
    lines to ``out/logs/harness.jsonl``, and every child process to ``out/logs/<name>.jsonl``
    (:mod:`tclfleet.logs`)."""

    def __init__(self, sc: FleetScenario, out: Path, progress: bool = True, metrics_port: int | None = None) -> None:
        from tclfleet import logs

        self.sc = sc
        self.out = out
        self.progress = progress
        self.metrics_port = metrics_port
        self.exporter = None
        self.metrics_url: str | None = None
        self.sup = Supervisor(log_dir=out / "logs", env=logs.child_env(out / "logs"))
        self.t0 = math.inf
        self.port = None
        self.endpoint = sc.router_endpoint
        self.keys = provision_keys(sc, out)
        self.signing_key_file = self.keys.key_file      # the coordinator's (rotate_key moves it to the next key)
        self.history = History(out / HISTORY_FILE, t0=time.time(), name=sc.name)
        self.agent_proc: dict[str, str] = {}       # agent -> process name
        self.proc_agents: dict[str, list[str]] = {}
        self.hostile: set[str] = set()      # agents the Byzantine nemesis turned
        self.agent_cfg: dict[str, dict] = {}
        self.neighbours: dict[str, list[str]] = {}
        self.next_index = sc.n
        self._ctl_seq = time.time_ns()
        self._worker_no = 0
        self.worker_site: dict[str, str] = {}
        self.site_ports: list[int] = []
        self.site_endpoints: list[str] = []
        self.epoch = time.time()
        self.net = None                             # emulated hosts ([hosts]): tclfleet.fleet.netfaults.TestNet
        self.agent_host: dict[str, int] = {}        # agent -> its emulated host
        self.host_procs: dict[int, list[str]] = {}  # host -> names of the processes running there
        # last: close() removes it, and nothing above may fail leaving it on the root logger
        self._root_level = logging.getLogger().level     # add_jsonl lowers it to INFO for the file; close restores it
        self._log_handler = logs.add_jsonl(out / "logs" / "harness.jsonl", process="harness")

    def t_run(self) -> float:
        return time.time() - self.t0

    def wait_live(self, n: int, timeout: float) -> bool:
        """True once ``n`` agents are live, False after ``timeout`` s; a bar shows agents live of
        ``n``, the rate they come up and the ETA."""
        from tclfleet.progress import bar

        end = time.monotonic() + timeout
        with bar(n, "spawn", unit="agent", enabled=self.progress, leave=False) as pb:
            while True:
                k = len(self.observer.live)
                if k > pb.n:                   # tqdm's rate and ETA need increments; a leave does not undo one
                    pb.update(min(k, n) - pb.n)
                if k >= n:
                    return True
                if time.monotonic() >= end:
                    log.warning("%d of %d agents live after %.0f s", k, n, timeout)
                    return False
                time.sleep(0.1)

    def start_metrics(self) -> None:
        """The OpenMetrics exporter over the observer's intake: commands sent = the valid commands
        the observer verified; signal frames and telemetry (the metered live score) seen through a
        history tap."""
        from coordinator.openmetrics import FleetCollector, RecordTap, serve

        # a bin is metered once every agent has reported past it: three telemetry periods of fleet time
        tap = RecordTap(speedup=self.sc.speedup, epoch=self.epoch,
                        margin_s=max(30.0, 3 * self.sc.speedup / self.sc.telemetry_hz))
        self.history.taps.append(tap)
        try:
            self.exporter = serve(FleetCollector(self.observer.intake, commands=lambda: tap.commands, tap=tap),
                                  self.metrics_port, "127.0.0.1")
        except OSError as e:   # a port in use is the caller's choice gone wrong: exit 2 naming the flag
            from tclbase.errors import UsageError

            raise UsageError(f"--metrics-port {self.metrics_port}: {e}") from None
        self.metrics_url = self.exporter.url
        self.history.event("metrics_up", None, url=self.metrics_url)
        log.info("metrics on %s", self.metrics_url, extra={"url": self.metrics_url})
        if self.progress:
            print(f"metrics: {self.metrics_url}", file=sys.stderr, flush=True)

    def execute(self) -> dict[str, Any]:
        sc = self.sc
        if sc.hosts is not None:
            self.start_hosts()
        self.start_router()
        # the observer verifies what the agents verify: the fleet key and the key a rotation moves to
        keys = self.keys
        ring = keys.key if keys.next_key_file is None else [keys.key, load_key(keys.next_key_file)]
        if self.net is not None:
            self.observer = Observer(sc.fleet_id, [], self.history, ring,
                                     host_endpoints=[[self.host_socket(i)] for i in range(sc.hosts.count)],
                                     host_of=self.agent_host).start()
        else:
            self.observer = Observer(sc.fleet_id, [self.endpoint], self.history, ring).start()
        if self.metrics_port is not None:
            self.start_metrics()
        t_spawn = time.time()
        log.info("spawning %d agents (%s hosting)", sc.n, sc.hosting, extra={"agents": sc.n, "hosting": sc.hosting})
        self.start_agents()
        # each agent process imports numpy and zenoh (~0.3 s of CPU): allow for it on small machines
        up = self.wait_live(sc.n, timeout=60 + (0.5 if sc.hosting == "processes" else 0.05) * sc.n)
        spawn_s = time.time() - t_spawn
        self.history.event("fleet_up", None, live=len(self.observer.live), spawn_s=spawn_s)
        log.info("fleet up: %d live in %.1f s", len(self.observer.live), spawn_s,
                 extra={"live": len(self.observer.live), "spawn_s": round(spawn_s, 3)})
        if not up:
            raise RuntimeError(f"only {len(self.observer.live)} of {sc.n} agents came up in time")
        self.t0 = time.time()
        res_up = self.sup.resources()   # steady-state costs are end minus this
        self.history.meta("t0", self.t0)
        self.history.meta("scenario", sc.source)
        self.history.meta("agents", self.agent_cfg)
        if self.net is not None:
            self.history.meta("hosts", {"agents": self.agent_host, "count": sc.hosts.count,
                                        "addrs": [self.net.addr(i) for i in range(sc.hosts.count)],
                                        "transport": sc.hosts.transport})
        self.start_coordinator()
        schedule = list(sc.nemesis)
        if "command_safety" in sc.checkers.enabled and not any(f.fault == "forge" for f in schedule):
            # the checker requires every live agent to reject forged and replayed commands: send some
            from .scenario import Fault
            schedule.append(Fault(min(sc.duration_s / 2, max(sc.duration_s - 5.0, 0.0)), "forge", {"count": 1}))
        nem = Nemesis(self, schedule, sc.seed).start()
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=int(sc.duration_s), desc=f"fleet {sc.name}", unit="s", disable=None,
                       bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} s {postfix}", file=sys.stderr)
        shown = 0
        try:
            while self.t_run() < sc.duration_s:
                time.sleep(0.25)
                if bar is not None:
                    el = int(min(self.t_run(), sc.duration_s))
                    bar.update(el - shown)
                    shown = el
                    lat = self.observer.intake.live_frames()
                    if lat:
                        p = sum(tm["P"] for tm in lat)
                        modes = {tm["mode"] for tm in lat}
                        bar.set_postfix_str(f"live {len(lat)}  P_agg {p:.0f} kW  mode {'/'.join(sorted(modes))}")
        finally:
            if bar is not None:
                bar.close()
            nem.stop()
        info = {"spawn_s": spawn_s, "nemesis_errors": nem.errors, "resources": self.sup.resources(),
                "resources_at_up": res_up, "observer_counters": dict(self.observer.counters),
                "observer_inbox": self.observer.inbox_stats(), "history_shed": self.history.shed,
                "valid_alphas": sorted(self.observer.valid_alphas), "endpoint": self.endpoint,
                "sites": self.site_endpoints, "worker_site": self.worker_site,
                "hosts": None if self.net is None else {"tag": self.net.tag,
                                                        "namespaces": self.net.names(),
                                                        "agents_per_host": {h: sum(1 for x in self.agent_host.values()
                                                                                   if x == h)
                                                                            for h in range(sc.hosts.count)}}}
        return info

    def close(self) -> None:
        if self.exporter is not None:
            self.exporter.close()
            self.exporter = None
        for c in self.sup.by_role("worker"):
            if c.stopped:
                self.sup.signal(c.name, signal.SIGCONT)
        self.end_agents()    # device workers: their rooms' records first (runagents)
        self.sup.shutdown(timeout=10.0)
        if hasattr(self, "observer"):
            self.observer.stop()
        if self.net is not None:
            import shutil

            self.net.close()
            shutil.rmtree(self.sock_dir, ignore_errors=True)
            self.history.event("hosts_down", None)
        self.history.close()
        logging.getLogger().removeHandler(self._log_handler)
        logging.getLogger().setLevel(self._root_level)
        self._log_handler.close()



def run_fleet(sc: FleetScenario, out: Path, progress: bool = True, overwrite: bool = False,
              dashboard: dict[str, Any] | None = None, metrics_port: int | None = None) -> tuple[bool, Path]:
    """Run a scenario into run folder ``out``; returns ``(all checkers passed, out)``.

    ``dashboard``: serve the live dashboard of the run (``{"host", "port", "linger_s", "on_url"}``;
    ``on_url(url, run_folder)`` is called once it listens, with the folder the run writes into),
    fed by the history as it is written; the checkers' verdicts appear on it, and it stays up
    ``linger_s`` seconds after the report. ``metrics_port``: OpenMetrics of the run on that port."""
    from tclbase.runfolder import atomic_dir, write_json

    with atomic_dir(out, overwrite=overwrite) as tmp:
        run = FleetRun(sc, tmp, progress=progress, metrics_port=metrics_port)
        server = _start_dashboard(run, sc, tmp, dashboard) if dashboard is not None else None
        try:
            try:
                info = run.execute()
            finally:
                run.close()
            write_json(tmp / "run.json", info)
            ok = judge_and_report(tmp, sc, info, progress, server)
            if server is not None and dashboard.get("linger_s"):
                time.sleep(float(dashboard["linger_s"]))
        finally:
            if server is not None:
                server.stop()
    return ok, out



def judge_and_report(folder: Path, sc: FleetScenario, info: dict[str, Any], progress: bool = True,
                     server: Any = None) -> bool:
    """The run's last phase, once every process is down: the checkers judge the history in
    ``folder`` and draw their plots, the live dashboard (``server``) shows the verdicts, and the
    report is written. Returns whether every checker passed."""
    from .checkers import run_checkers
    from .report import write_report

    verdicts = run_checkers(folder / HISTORY_FILE, sc, progress=progress)
    if server is not None:
        server.board.verdicts(verdicts)
    write_report(folder, sc, verdicts, info, progress=progress)
    return all(v.passed for v in verdicts)


def _start_dashboard(run: FleetRun, sc: FleetScenario, folder: Path, opts: dict[str, Any]):
    """The live dashboard of ``run``: a board tapping its history, served until the run ends."""
    from tclfleet.dashboard.board import Board
    from tclfleet.dashboard.server import DashboardServer

    board = Board(sc.fleet_id, agents=sc.agent_ids(), title=sc.name)
    run.history.taps.append(board.feed)
    server = DashboardServer(board, opts.get("host", "127.0.0.1"), int(opts.get("port", 0)),
                             info={"run_folder": str(folder), "scenario": sc.name}).start()
    on_url = opts.get("on_url")
    if on_url is not None:
        on_url(server.url, folder)
    return server

