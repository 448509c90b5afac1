"""``tclfleet bridge``: the board's agents as fleet agents on Zenoh, their law run on the board.

Each of the board's agents is a full :class:`edge_agent.agent.Agent` in this process — liveliness
token, gossip (ratio consensus) with its neighbours, telemetry, commands — whose law object is a
:class:`BoardLaw`: every control tick goes over serial as a TICK_ONE frame (fleet clock, mode,
α, slot, the consensus frequency and the regulation duty offset ``dd``, if any) and the board
answers with the switch samples, temperature, phase and lock-out count, and shows the samples on
that agent's LED. The law's compressor lock-out, ``arc_edges`` and ``cycle_factor`` go to the
board in CONFIG.

Commands are **verified on the host**: the agent's own ``handle_command`` checks the signature,
fleet, expiry and replay (edge_agent.verifier) before any field of it reaches the board, so the
board only ever receives verified α/slot/mode values (it has no key and no room for one).

The link survives the board resetting and the cable being pulled: a reset shows as a HELLO frame
(or a NACK "bad state" because the board came back in standalone mode), a pulled cable as a
serial error or a timeout. A reconnect thread then reopens the port and re-configures the board
with each agent's last reported temperature and phase. Meanwhile the agents stay in the fleet
(they keep gossiping: their frequency estimate is still valid) and count ``board_offline_ticks``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from functools import partial
from pathlib import Path

import msgspec
import numpy as np
import serial

from edge_agent.law import LawConfig, TCLParams, TCLState, regulation_state
from edge_agent.law.state import HELD_LONG

from . import board_tcls
from . import protocol as pr


class BoardConnection:
    """The serial link to one board, shared by its agents (used from the worker's scheduler
    thread; a background thread reconnects)."""

    def __init__(self, url: str, law: LawConfig, tcls: list[dict], baud: int = 115200, timeout: float = 0.5,
                 retry_s: float = 0.5, boot_s: float = 3.0) -> None:
        self.url, self.baud, self.timeout, self.retry_s, self.boot_s = url, baud, timeout, retry_s, boot_s
        self.law, self.tcls = law, tcls
        self.last = [{"T": p["T0"], "theta": p["theta0"]} for p in tcls]
        self.counters = {"board_connects": 0, "board_resets": 0, "board_errors": 0, "board_ticks": 0}
        self.identity: dict | None = None
        self.last_error = ""
        self._lock = threading.Lock()
        self._ser = None
        self._link: pr.BoardLink | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._reconnect_loop, name="board-reconnect", daemon=True)

    @property
    def connected(self) -> bool:
        return self._link is not None

    def start(self) -> BoardConnection:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._drop()
        self._thread.join(timeout=5)

    def wait_connected(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not self.connected:
            time.sleep(0.05)
        return self.connected

    # -------------------------------------------------------------- link management
    def _drop(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser, self._link = None, None

    def _configure(self, link: pr.BoardLink) -> None:
        c = self.law
        link.set_mode(pr.MODE_BRIDGED)
        link.request(pr.CONFIG, pr.law_config_payload(c, len(self.tcls)), expect=pr.ACK)
        for i, p in enumerate(self.tcls):
            st = self.last[i]
            link.request(pr.SET_AGENT, pr.agent_payload(i, p["P"], p["R"], p["C"], p["Ta"], p["Ts"], p["delta"],
                                                        p["d"], p["f_nat"], p.get("k", i), st["T"], st["theta"]),
                         expect=pr.ACK)
        link.hellos.clear()

    def _open(self) -> None:
        ser = serial.serial_for_url(self.url, baudrate=self.baud, timeout=0.02)
        link = pr.BoardLink(ser, timeout=self.timeout)
        try:
            end = time.monotonic() + self.boot_s       # opening a real Uno resets it (bootloader ~1.5 s)
            while True:
                try:
                    self.identity = link.ping(timeout=0.3)
                    break
                except pr.ProtocolError:
                    if time.monotonic() > end:
                        raise
            self._configure(link)
        except Exception:
            ser.close()
            raise
        self._ser, self._link = ser, link
        self.counters["board_connects"] += 1

    def _reconnect_loop(self) -> None:
        while not self._stop.is_set():
            if self._link is None:
                with self._lock:
                    if self._link is None and not self._stop.is_set():
                        try:
                            self._open()
                        except Exception:
                            self._drop()
            self._stop.wait(self.retry_s)

    # -------------------------------------------------------------- the law path
    def tick_one(self, idx: int, mode: str, t: float, alpha: float, f: float, slot: int,
                 dd: float | None = None) -> dict | None:
        """One tick of agent ``idx`` on the board with duty offset ``dd`` (None: own duty); None
        when the board is not reachable."""
        if not self._lock.acquire(blocking=False):
            return None                                   # (re)connecting right now
        try:
            link = self._link
            if link is None:
                return None
            for attempt in range(3):
                try:
                    if link.hellos:                        # the board reset since the last frame
                        self.counters["board_resets"] += 1
                        self._configure(link)
                    r = link.tick_one(idx, mode, t, alpha, f, slot, dd=dd)
                    break
                except pr.ProtocolError as e:
                    # a reset shows as a HELLO (maybe after a lost request) or as a NACK "bad state"
                    # (the board is back in standalone mode): re-configure on the same link
                    if attempt < 2 and (link.hellos or "NACK code 4" in str(e)):
                        if not link.hellos:
                            self.counters["board_resets"] += 1
                            self._configure(link)
                        continue
                    raise
            self.last[idx] = {"T": r["T"], "theta": r["theta"]}
            self.counters["board_ticks"] += 1
            return r
        except (pr.ProtocolError, serial.SerialException, OSError) as e:
            self.counters["board_errors"] += 1
            self.last_error = f"{type(e).__name__}: {e}"
            self._drop()
            return None
        finally:
            self._lock.release()


class BoardLaw:
    """Stands in for :class:`edge_agent.lawpath.LawRunner` in an Agent (its ``make_law``): same
    ``tick`` and state properties (``T``, ``theta``, ``s``, ``guard``, ``overrides``, ``duty``,
    ``lockouts``, ``energy``), the tick computed on the board; ``count`` is the agent's counter."""

    BOARD_MODE = {"desync": "law", "sync": "law", "regulate": "law", "free": "free", "thermostat": "thermostat"}

    def __init__(self, conn: BoardConnection, idx: int, cfg: LawConfig, count=lambda key, n=1: None) -> None:
        self.conn, self.idx, self.cfg = conn, idx, cfg
        p = conn.tcls[idx]
        self.T, self.theta, self.s, self.guard, self.overrides = p["T0"], p["theta0"], 0, 0, 0
        self.lockouts, self.held, self.energy = 0, HELD_LONG, 0.0
        self.duty_cmd: float | None = None               # d' in force on the board (None: own d)
        self.count = count                               # the agent's counter (board_ticks, board_offline_ticks)
        # the worker ticks agents with equal keys in one vectorised host call (lawpath.tick_many);
        # a unique key keeps each board agent in a group of its own, ticked through tick()
        self.cfg_key = ("tclfleet.firmware.BoardLaw", id(conn), idx)
        self._p = TCLParams(**{k: np.array([float(p[k])]) for k in ("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat")})

    @property
    def duty(self) -> float:
        """The duty in force (the own d when unregulated), as LawRunner.duty."""
        return float(self._p.d[0]) if self.duty_cmd is None else self.duty_cmd

    def _offset(self, dd_fn, f: float) -> float:
        """``dd_fn(up, down)`` with this TCL's flexibility computed on the host from the board's
        last reported state (T, s, held) at this tick's frequency — what LawRunner does."""
        st = TCLState(T=[self.T], s=[self.s], theta=[self.theta], f=[f], held=[self.held])
        up, down, _ = regulation_state(self._p, st, self.cfg)
        return float(dd_fn(float(up[0]), float(down[0])))

    def tick(self, mode: str, t: float, f: float, alpha: float, slot: int, dd=None) -> np.ndarray:
        """One control tick on the board with duty offset ``dd``, applied with ``set_duty`` before
        the tick (sent as an int16 of 1e-4 duty; None: own duty; thermostat mode ignores it). ``dd``
        may also be the agent's ``dd_fn(up, down)``: its offset is used in ``regulate`` mode; in
        ``desync`` it is called for its side effect only (the gossiped totals), as LawRunner."""
        a = alpha if mode in ("desync", "regulate") else 0.0
        if callable(dd):
            if mode == "regulate":
                dd = self._offset(dd, f)
            else:
                if mode == "desync":
                    self._offset(dd, f)
                dd = None
        r = self.conn.tick_one(self.idx, self.BOARD_MODE[mode], t, a, f, slot, dd)
        m = self.cfg.samples_per_tick
        if r is None:
            self.count("board_offline_ticks")
            return np.full(m, self.s, dtype=np.int8)
        self.T, self.theta, self.s, self.guard, self.overrides = r["T"], r["theta"], r["s"], r["guard"], r["overrides"]
        self.lockouts, self.held, self.duty_cmd = r["lockouts"], r["held"], r["duty"]
        self.energy += float(self._p.P[0]) * float(sum(r["samples"])) * self.cfg.dt / 3600.0
        self.count("board_ticks")
        return np.asarray(r["samples"], dtype=np.int8)


def law_config(d: dict) -> LawConfig:
    """A LawConfig from a law dict (``board_tcls.LAW``, a golden vector's config): its ``[law]`` keys,
    each checked against the declaration; absent ones take the law's defaults."""
    return msgspec.convert(d, LawConfig)


class Bridge:
    """The board's agents (ids ``<prefix>0..3``) in a Worker, their law on the board."""

    def __init__(self, url: str, config_factory, fleet: str = "default", prefix: str = "uno",
                 neighbours: list[str] | None = None, baud: int = 115200, agent_kw: dict | None = None) -> None:
        from edge_agent.config import AgentConfig
        from edge_agent.worker import Worker

        self.law = law_config(board_tcls.LAW)
        self.tcls = [dict(p) for p in board_tcls.TCLS]
        self.ids = [f"{prefix}{i}" for i in range(len(self.tcls))]
        self.worker = Worker(config_factory, session_mode="shared")
        extra = list(neighbours or [])
        kw = dict(agent_kw or {})

        def configs(law: LawConfig) -> list:
            return [AgentConfig(id=aid, fleet=fleet, neighbours=[n for n in self.ids if n != aid] + extra,
                                f=p["f_nat"], d=p["d"], P=p["P"], Ta=p["Ta"], Ts=p["Ts"], delta=p["delta"],
                                T0=p["T0"], theta0=p["theta0"], law=law, **kw)
                    for aid, p in zip(self.ids, self.tcls)]
        self.cfgs = configs(self.law)
        # one law for the board: an agent's automatic lock-out ("auto", resolved by AgentConfig) depends on its
        # own cycle, the board has one CONFIG for all — the longest of them, for every agent
        on, off = max(c.law.min_on for c in self.cfgs), max(c.law.min_off for c in self.cfgs)
        if (on, off) != (self.law.min_on, self.law.min_off):
            self.law = msgspec.structs.replace(self.law, min_on=on, min_off=off)
            self.cfgs = configs(self.law)
        self.conn = BoardConnection(url, self.law, self.tcls, baud=baud)
        self.agents: list = []

    def start(self, connect_timeout: float = 10.0) -> Bridge:
        self.conn.start()
        self.conn.wait_connected(connect_timeout)       # agents start anyway: the board may come later
        self.worker.start()
        for i, cfg in enumerate(self.cfgs):
            # the agent runs its law on the board: a BoardLaw counting into the agent's counters
            self.agents.append(self.worker.add_agent(cfg, make_law=partial(BoardLaw, self.conn, i, self.law)))
        return self

    def status(self) -> dict:
        return {"board": {"url": self.conn.url, "connected": self.conn.connected, **self.conn.counters,
                          "last_error": self.conn.last_error},
                "agents": [{"id": a.id, "f": a.estimate, "mode": a.mode, "alpha": a.alpha, "slot": a.slot,
                            "s": a.law.s, "T": round(a.law.T, 4), "live": len(a.live),
                            "offline_ticks": a.counters.get("board_offline_ticks", 0)} for a in self.agents]}

    def stop(self) -> None:
        self.worker.stop()
        self.conn.close()


def run_bridge(args: argparse.Namespace) -> int:
    from tclbase.errors import ConfigError, UsageError
    from tclbase.zsession import zenoh_config

    if args.check:
        conn = BoardConnection(args.port, law_config(board_tcls.LAW), board_tcls.TCLS, baud=args.baud)
        try:
            ser = serial.serial_for_url(args.port, baudrate=args.baud, timeout=0.02)
        except (serial.SerialException, ValueError, OSError) as e:
            raise UsageError(f"cannot open {args.port}: {e}") from None
        with ser:
            link = pr.BoardLink(ser)
            end = time.monotonic() + conn.boot_s
            while True:
                try:
                    ident = link.ping(timeout=0.3)
                    break
                except pr.ProtocolError:
                    if time.monotonic() > end:
                        raise UsageError(f"no tclfleet firmware answering at {args.port}") from None
            print(json.dumps({"board": ident, "stats": link.stats()}))
        return 0
    try:
        factory = lambda: zenoh_config(args.zenoh_config, args.mode, args.connect, args.listen)  # noqa: E731
        factory()
    except ConfigError as e:
        raise UsageError(str(e)) from None
    kw: dict = {"speedup": args.speedup, "telemetry_hz": args.telemetry_hz, "initial_mode": args.initial_mode}
    if args.epoch is not None:
        kw["epoch"] = args.epoch
    if args.command_key:
        from edge_agent.fleetkeys import KeyFileError, load_key
        try:
            load_key(args.command_key)   # a bad or exposed key file is an exit 2 now, not ignored commands
        except KeyFileError as e:
            raise UsageError(str(e)) from None
        kw["command_key_file"] = args.command_key
        # the last accepted sequences survive a restart: a captured command replayed after one is refused
        from edge_agent.cli import default_state_dir

        sd = Path(args.state_dir) if args.state_dir else default_state_dir(f"bridge-{args.prefix}")
        try:
            sd.mkdir(parents=True, exist_ok=True, mode=0o700)
            from edge_agent.verifier import check_state_file

            check_state_file(sd, args.fleet)
        except (OSError, ValueError) as e:
            raise UsageError(f"--state-dir {sd}: {e}") from None
        kw["state_dir"] = str(sd.resolve())
        if not args.state_dir:
            print(f"tclfleet bridge: sequence state in {sd} (--state-dir to choose)", file=sys.stderr)
    nbrs = [n for n in (args.neighbours or "").split(",") if n]
    try:
        br = Bridge(args.port, factory, fleet=args.fleet, prefix=args.prefix, neighbours=nbrs, baud=args.baud,
                    agent_kw=kw)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    br.start()
    print(json.dumps({"bridge": args.port, "fleet": args.fleet, "agents": br.ids}), flush=True)
    t_end = time.monotonic() + args.duration if args.duration else None
    try:
        while not stop.is_set():
            stop.wait(args.status_every or 1.0)
            if args.status_every:
                print(json.dumps(br.status()), flush=True)
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        print(json.dumps(br.status()), flush=True)
        br.stop()
    return 0
