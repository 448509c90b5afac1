"""The nemesis: faults on a schedule, applied to a live fleet, every one recorded in the history.

Each scenario entry ``{t_s, fault, ...}`` (seconds after the fleet is up) maps to one action:

==========================  ================================================================
``links``                   drop / delay+jitter / duplication / reordering on every gossip link
                            (the agents' receive-path fault layer, pushed over ``.../ctl``),
                            healed after ``duration_s``
``partition``               a random ``fraction`` of the live agents is cut off from the rest
                            for ``duration_s``, then heals
``kill``                    SIGKILL of ``count`` agents' processes (hosting ``processes``: exactly
                            those thermostats; otherwise the workers hosting them); with
                            ``restart_after_s`` they come back, same ids, fresh state
``kill_worker``             SIGKILL of ``count`` whole worker processes
``stop``                    SIGSTOP of ``count`` agents' processes for ``duration_s``, then SIGCONT
``router_restart``          SIGKILL of the router, restarted on the same port after ``down_s``
``coordinator_restart``     SIGKILL of the coordinator, restarted after ``down_s``
``skew``                    clock offset/skew on ``count`` agents for ``duration_s``
``churn``                   ``leave`` agents SIGKILLed and ``join`` new agents started, wired to
                            live neighbours (their neighbour lists updated at run time)
``forge``                   ``count`` forged (wrong key) and ``count`` replayed commands put on
                            the command key
``net_partition``           emulated hosts (``[hosts]``): nftables drops between the ``groups``
                            of hosts (default: first half against the rest) for ``duration_s``
``net_loss``                ``percent`` of the packets into ``host`` (from ``peer``, of ``proto``)
                            dropped at random (nftables ``numgen``) for ``duration_s``
``net_rate``                ``host``'s link limited to ``kbit`` (``tc tbf``) for ``duration_s``
``link_down``               ``host``'s link down (``ip link``) for ``duration_s``, then up
``host_kill``               SIGKILL of every process of ``host`` (router, workers, coordinator);
                            with ``restart_after_s`` they come back
``byzantine``               ``count`` live agents (default 5 %) turn hostile inside their own
                            processes (ctl ``op = "byzantine"``): the ``attacks`` of
                            ``edge_agent.byzantine`` (inflate, totals, rounds, silent) dealt out
                            in turn; honest again after ``duration_s`` if given
``leaked_key``              ``count`` commands signed with the fleet's real key (a leaked key)
                            under a sequence number 10⁶ s in the future and an α no valid
                            command carries: every agent must refuse them (``future``) and keep
                            obeying the coordinator
``rotate_key``              the coordinator signs with the fleet's next key from now on (SIGHUP;
                            every agent was provisioned with it, ``[command] next_key_file``):
                            every agent must obey it within one re-sign period
==========================  ================================================================

Packet-level faults are recorded with what was really installed (nftables rule handles, qdiscs,
commands) and, at the heal, the packets each rule dropped (its counters).

Targets are drawn from the live agents by a generator seeded from the scenario seed.

Faults at any scale. A partition or skew names its agents by a **group rule**
(``edge_agent.faults.select_group``: a salt and a hash threshold chosen so that exactly the drawn
number of the live agents fall below it), so one ctl frame of a few hundred bytes carries a 50 %
partition of 10,000 agents; the agents decide membership from the rule. The history records the
members the rule selects.

Confirmation. Every fault spec the nemesis pushes has the ctl ``seq`` it was sent with; agents
report the seq of the spec in force in their telemetry counters (``ctl_faults_seq``). After each
push the nemesis polls the harness's latest telemetry until every agent live at the push reports
that seq or a later one (or a deadline of a few telemetry periods passes; half-way it pushes the
spec once more) and records a ``fault_applied`` event: ``applied`` of ``expected`` agents, the
ids of up to 20 that did not confirm, and whether it was the fault or its heal.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from edge_agent.faults import select_group

if TYPE_CHECKING:
    from .history import History
    from .scenario import Fault


class FleetControl(Protocol):
    """What the nemesis may do to a running fleet (``tclfleet.fleet.run.FleetRun`` implements it);
    the nemesis knows nothing else about the run."""

    history: History           # where every fault, heal and confirmation is recorded

    def confirm_wait_s(self) -> float: ...   # how long to wait for agents to confirm a fault spec
    def t_run(self) -> float: ...
    def live_agents(self) -> list[str]: ...
    def kill_agents(self, agents: list[str]) -> list[str]: ...
    def kill_workers(self, count: int, rng: np.random.Generator) -> list[str]: ...
    def signal_agents(self, agents: list[str], stop: bool) -> list[str]: ...
    def continue_processes(self, names: list[str]) -> None: ...
    def respawn_agents(self, agents: list[str]) -> None: ...
    def join_agents(self, count: int, rng: np.random.Generator) -> list[str]: ...
    def kill_router(self, host: int = 0) -> None: ...
    def start_router(self) -> None: ...
    def kill_coordinator(self) -> None: ...
    def start_coordinator(self) -> None: ...
    def publish_faults(self, spec: dict) -> int: ...
    def reported_faults_seq(self, agents: list[str]) -> dict[str, int]: ...
    def forge_commands(self, count: int) -> dict[str, int]: ...
    def turn_hostile(self, assign: dict[str, str]) -> None: ...
    def leaked_key_commands(self, count: int) -> dict[str, int]: ...
    def rotate_key(self) -> dict[str, str]: ...
    def network(self) -> Any: ...            # the emulated hosts (tclfleet.fleet.netfaults.TestNet) or None
    def kill_host(self, host: int) -> dict[str, Any]: ...
    def restart_host(self, host: int) -> None: ...


HEAL_GRACE_S = 2.0


class Nemesis:
    """Runs the schedule on its own thread; :attr:`windows` lists (start, end, fault) for checkers."""

    def __init__(self, run: FleetControl, schedule: list[Fault], seed: int) -> None:
        self.run = run
        self.rng = np.random.default_rng([seed, 0xFA17])
        # the fault layer's seed per push, apart: a re-push must not shift the targets drawn later
        self.spec_rng = np.random.default_rng([seed, 0x5EED])
        self._heap: list = []
        self._tie = itertools.count()
        for f in schedule:
            self._push(f.t_s, self._start, f)
        self.links: dict[int, dict] = {}        # active link faults by id
        self.partitions: dict[int, tuple[dict, float]] = {}  # id -> (group rule, end wall time)
        self.clock: dict[int, dict] = {}                     # id -> clock group {salt, max, offset_s, skew_ppm}
        self._ids = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors: list[str] = []

    def _push(self, t_s: float, fn, *args: Any) -> None:
        heapq.heappush(self._heap, (t_s, next(self._tie), fn, args))

    def start(self) -> Nemesis:
        self._thread = threading.Thread(target=self._loop, name="nemesis", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(30.0)
        # confirmations still waiting are recorded with what the agents reported by now
        for _, _, fn, args in sorted(self._heap):
            if fn == self._confirm:
                self._confirm(*args[:4], -math.inf, -math.inf, True)
        self._heap.clear()

    def _loop(self) -> None:
        while not self._stop.is_set():
            now = self.run.t_run()
            if self._heap and self._heap[0][0] <= now:
                _, _, fn, args = heapq.heappop(self._heap)
                try:
                    fn(*args)
                except Exception as e:  # a failed action is recorded, the run goes on
                    self.errors.append(f"{fn.__name__}: {e!r}")
                    self.run.history.event("nemesis_error", None, error=repr(e))
                continue
            wait = min(0.2, self._heap[0][0] - now) if self._heap else 0.2
            self._stop.wait(max(wait, 0.005))

    # ------------------------------------------------------------------ helpers
    def _pick(self, count: int, pool: list[str] | None = None) -> list[str]:
        pool = sorted(pool if pool is not None else self.run.live_agents())
        count = min(count, len(pool))
        return [pool[i] for i in self.rng.choice(len(pool), count, replace=False)] if count else []

    def publish(self) -> int:
        """Push the union of the active faults to every agent (one ctl message, fleet key); its seq."""
        now = time.time()
        spec: dict[str, Any] = {"seed": int(self.spec_rng.integers(2**31))}
        if self.links:
            spec["default"] = list(self.links.values())[-1]
        parts = []
        for group, end in self.partitions.values():
            if end > now:
                # the agents' copy outlives the heal, which removes it: no agent heals early on its own
                parts.append({"group": group, "start_s": 0.0, "end_s": end - now + HEAL_GRACE_S})
        if parts:
            spec["partitions"] = parts
        if self.clock:
            spec["clock_groups"] = list(self.clock.values())
        return self.run.publish_faults(spec)

    def _group(self, count: int, pool: list[str] | None = None) -> tuple[dict, list[str]]:
        """A group rule selecting ``count`` random agents of ``pool`` (default: the live ones)."""
        pool = sorted(pool if pool is not None else self.run.live_agents())
        return select_group(int(self.rng.integers(2**62)), pool, max(1, min(count, len(pool))))

    # ------------------------------------------------------------------ confirmation
    def _push_confirmed(self, f: Fault, what: str) -> None:
        """Publish the spec and schedule the read-back of how many live agents applied it."""
        expected = self.run.live_agents()
        seq = self.publish()
        wait = self.run.confirm_wait_s()
        now = self.run.t_run()
        self._push(now + 0.5, self._confirm, f, what, seq, expected, now + wait / 2, now + wait, False)

    def _confirm(self, f: Fault, what: str, seq: int, expected: list[str], retry_at: float, deadline: float,
                 retried: bool) -> None:
        seqs = self.run.reported_faults_seq(expected)
        missing = [a for a in expected if seqs.get(a, -1) < seq]
        now = self.run.t_run()
        if missing and now < deadline:
            if not retried and now >= retry_at:
                self.publish()   # the same faults once more (a newer seq confirms this one too)
                retried = True
            self._push(now + 0.5, self._confirm, f, what, seq, expected, retry_at, deadline, retried)
            return
        self.run.history.event("fault_applied", None, fault=f.fault, t_s=f.t_s, what=what, seq=seq,
                               applied=len(expected) - len(missing), expected=len(expected),
                               missing=missing[:20], republished=retried)

    def _record(self, fault: Fault, **detail: Any) -> None:
        self.run.history.event("fault", None, fault=fault.fault, t_s=fault.t_s, params=fault.params, **detail)

    def _heal(self, fault: Fault, **detail: Any) -> None:
        self.run.history.event("heal", None, fault=fault.fault, t_s=fault.t_s, **detail)

    # ------------------------------------------------------------------ actions
    def _start(self, f: Fault) -> None:
        p, k = f.params, f.fault
        if k == "links":
            i = next(self._ids)
            self.links[i] = {key: p[key] for key in ("drop", "delay_ms", "jitter_ms", "dist", "dup", "reorder",
                                                     "reorder_ms") if key in p}
            self._push_confirmed(f, "fault")
            self._record(f)
            self._push(self.run.t_run() + p.get("duration_s", 10.0), self._end_links, f, i)
        elif k == "partition":
            i = next(self._ids)
            live = self.run.live_agents()
            group, members = self._group(int(round(p.get("fraction", 0.5) * len(live))), live)
            dur = p.get("duration_s", 10.0)
            self.partitions[i] = (group, time.time() + dur)
            self._push_confirmed(f, "fault")
            self._record(f, members=members, group=group)
            self._push(self.run.t_run() + dur, self._end_partition, f, i)
        elif k == "kill":
            victims = self._pick(p.get("count", 1))
            killed = self.run.kill_agents(victims)
            self._record(f, agents=victims, processes=killed)
            if "restart_after_s" in p:
                self._push(self.run.t_run() + p["restart_after_s"], self._restart, f, victims)
        elif k == "kill_worker":
            names = self.run.kill_workers(p.get("count", 1), self.rng)
            self._record(f, processes=names)
        elif k == "stop":
            victims = self._pick(p.get("count", 1))
            names = self.run.signal_agents(victims, stop=True)
            self._record(f, agents=victims, processes=names)
            self._push(self.run.t_run() + p.get("duration_s", 5.0), self._cont, f, names)
        elif k == "router_restart":
            self.run.kill_router(p.get("host", 0))
            self._record(f, host=p.get("host", 0))
            self._push(self.run.t_run() + p.get("down_s", 2.0), self._router_up, f)
        elif k == "coordinator_restart":
            self.run.kill_coordinator()
            self._record(f)
            self._push(self.run.t_run() + p.get("down_s", 2.0), self._coordinator_up, f)
        elif k == "skew":
            i = next(self._ids)
            group, victims = self._group(p.get("count", 1))
            self.clock[i] = {**group, "offset_s": p.get("offset_s", 0.0), "skew_ppm": p.get("skew_ppm", 0.0)}
            self._push_confirmed(f, "fault")
            self._record(f, agents=victims, group=group)
            self._push(self.run.t_run() + p.get("duration_s", 10.0), self._end_skew, f, i)
        elif k == "churn":
            leave = self._pick(p.get("leave", 1))
            killed = self.run.kill_agents(leave)
            joined = self.run.join_agents(p.get("join", 1), self.rng)
            self._record(f, left=leave, processes=killed, joined=joined)
            self.publish()  # newcomers get the faults in force
        elif k == "forge":
            sent = self.run.forge_commands(p.get("count", 1))
            self._record(f, sent=sent["forged"] + sent["replayed"], **sent)
        elif k in ("net_partition", "net_loss", "net_rate", "link_down"):
            self._start_net(f)
        elif k == "byzantine":
            from tclbase.schema.frames import BYZ_ATTACKS

            live = self.run.live_agents()
            if p.get("worker"):
                # a compromised host: all agents of one live worker process
                procs = sorted(w for w, ags in self.run.proc_agents.items() if set(ags) & set(live))
                w = procs[int(self.rng.integers(len(procs)))] if procs else None
                victims = sorted(set(self.run.proc_agents.get(w, [])) & set(live))
            else:
                victims = self._pick(p.get("count", max(1, round(0.05 * len(live)))), live)
            # impersonation needs the host transport (on the agent transport another agent's key
            # is the ACL's to refuse): by default only where it can be tried
            attacks = list(p.get("attacks") or [a for a in BYZ_ATTACKS
                                                if a != "impersonate" or self.run.sc.transport == "host"])
            assign = {a: attacks[i % len(attacks)] for i, a in enumerate(victims)}
            self.run.turn_hostile(assign)
            self._record(f, hostile=assign)
            if "duration_s" in p:
                self._push(self.run.t_run() + p["duration_s"], self._end_byzantine, f, victims)
        elif k == "leaked_key":
            sent = self.run.leaked_key_commands(p.get("count", 1))
            self._record(f, **sent)
        elif k == "rotate_key":
            self._record(f, **self.run.rotate_key())
        elif k == "host_kill":
            killed = self.run.kill_host(p["host"])
            self._record(f, host=p["host"], **killed)
            if "restart_after_s" in p:
                self._push(self.run.t_run() + p["restart_after_s"], self._host_up, f)
        else:  # pragma: no cover - the scenario schema rejects unknown faults
            raise ValueError(k)

    def _start_net(self, f: Fault) -> None:
        """A packet-level fault on the emulated hosts, healed after ``duration_s``."""
        p, k, net = f.params, f.fault, self.run.network()
        if k == "net_partition":
            count = len(net.host_ns)
            groups = p.get("groups") or [list(range(count // 2)), list(range(count // 2, count))]
            rec = net.partition(groups, action=p.get("action", "drop"))
            self._record(f, groups=groups, installed=rec)
        elif k == "net_loss":
            rec = net.loss(p["host"], p.get("percent", 20.0), peer=p.get("peer"), proto=p.get("proto"))
            self._record(f, host=p["host"], installed=rec)
        elif k == "net_rate":
            rec = net.rate(p["host"], p["kbit"])
            self._record(f, host=p["host"], installed=rec)
        else:
            rec = net.link_down(p["host"])
            self._record(f, host=p["host"], installed=rec)
        self._push(self.run.t_run() + p.get("duration_s", 10.0), self._end_net, f, rec)

    def _end_net(self, f: Fault, rec: dict) -> None:
        net = self.run.network()
        if f.fault in ("net_partition", "net_loss"):
            dropped = net.counters(rec)     # what the rules really dropped, before they go
            self._heal(f, removed=net.heal(rec), dropped=dropped)
        elif f.fault == "net_rate":
            self._heal(f, removed=net.unrate(f.params["host"]))
        else:
            self._heal(f, removed=net.link_up(f.params["host"]))

    def _end_byzantine(self, f: Fault, victims: list[str]) -> None:
        self.run.turn_hostile({a: "honest" for a in victims})
        self._heal(f, agents=victims)

    def _host_up(self, f: Fault) -> None:
        self.run.restart_host(f.params["host"])
        self._heal(f, host=f.params["host"])
        self.publish()

    def _end_links(self, f: Fault, i: int) -> None:
        self.links.pop(i, None)
        self._push_confirmed(f, "heal")
        self._heal(f)

    def _end_partition(self, f: Fault, i: int) -> None:
        self.partitions.pop(i, None)
        self._push_confirmed(f, "heal")
        self._heal(f)

    def _end_skew(self, f: Fault, i: int) -> None:
        self.clock.pop(i, None)
        self._push_confirmed(f, "heal")
        self._heal(f)

    def _restart(self, f: Fault, victims: list[str]) -> None:
        self.run.respawn_agents(victims)
        self._heal(f, agents=victims)
        self.publish()

    def _cont(self, f: Fault, names: list[str]) -> None:
        self.run.continue_processes(names)
        self._heal(f, processes=names)

    def _router_up(self, f: Fault) -> None:
        self.run.start_router()
        self._heal(f)

    def _coordinator_up(self, f: Fault) -> None:
        self.run.start_coordinator()
        self._heal(f)
