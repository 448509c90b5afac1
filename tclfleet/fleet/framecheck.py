"""The checkers of what the agents' counters and reports say about frames and commands:

* ``command_safety``: no agent ever ran an (α, mode) pair that no valid signed command carried
  (besides its initial mode at α = 0 and the thermostat fallback when a command expires); the run
  sent forged **and** replayed commands, and every agent live across each such burst counted a
  rejection of every one of them (forged: ``bad_signature``/``unknown_key``; replayed:
  ``replayed``, or ``expired``).
* ``liveness`` (limit ``liveness_gap_s``): every agent that should be alive (not killed/stopped,
  router up) reported at least every ``liveness_gap_s``.
* ``accounting`` (limit ``accounting_slack``): per agent, gossip frames received + injected
  duplicates = dropped invalid + dropped by the nemesis + accepted (+ still in the delay heap,
  never < 0); and fleet-wide, in every window free of membership and process events (kills, stops,
  restarts, joins, leaves, neighbour-list changes), the frames sent (Δ ``tx_gossip`` of each agent
  × the live agents listening to it) equal the frames the receivers counted (Δ ``rx_gossip``)
  within the interpolation slack: the nemesis' link faults, partitions and duplicates act after a
  frame is received and are counted there, so nothing else may go missing.
"""

from __future__ import annotations

import math

import numpy as np

# the faults that need emulated hosts: one table
from tclbase.schema.nemesis import NET_FAULTS

from .history import Run
from .scenario import FleetScenario
from .timeline import counter_at, expected_down, fault_windows
from .verdict import Verdict

FORGED_REASONS = ("cmd_rejected_bad_signature", "cmd_rejected_unknown_key")
REPLAY_REASONS = ("cmd_rejected_replayed", "cmd_rejected_expired")


def check_command_safety(run: Run, sc: FleetScenario, valid_alphas: list[float] | None = None) -> Verdict:
    cmds = run.events_of("command")
    alphas = {float(e["detail"]["alpha"]) for e in cmds}
    if valid_alphas is not None:
        alphas &= set(map(float, valid_alphas))
    pairs = {(float(e["detail"]["alpha"]), e["detail"]["mode"]) for e in cmds if float(e["detail"]["alpha"]) in alphas}
    fallback = {(a, "thermostat") for a in alphas | {0.0}}   # an expired command leaves its α in place
    bad = []
    for a, arr in run.tm.items():
        allowed = pairs | fallback | {(0.0, run.agents.get(a, {}).get("initial_mode", "free"))}
        for al, mode, t in zip(arr["alpha"], arr["mode"], arr["t_run"]):
            if (float(al), mode) not in allowed:
                bad.append({"agent": a, "t": float(t), "alpha": float(al), "mode": str(mode)})
                break
    # every forged and every replayed command: rejected by every agent live across the burst
    forges = run.events_of("forged")
    n_forged = sum(e["detail"].get("forged", 0) for e in forges)
    n_replayed = sum(e["detail"].get("replayed", 0) for e in forges)
    settle = 2.0 / sc.telemetry_hz + 1.0   # the rejections show in the next telemetry frames
    downs = expected_down(run)
    missed, judged = [], 0
    for e in forges:
        tf, nf, nr = e["t_run"], e["detail"].get("forged", 0), e["detail"].get("replayed", 0)
        for a, arr in run.tm.items():
            t = arr["t_run"]
            i0 = np.searchsorted(t, tf, side="right") - 1            # last report before the burst
            i1 = np.searchsorted(t, tf + settle, side="left")        # first report after it settled
            if i0 < 0 or i1 >= t.size or tf - t[i0] > sc.checkers.liveness_gap_s:
                continue                                             # not live across the burst
            if any(lo <= t[i1] and t[i0] <= hi for lo, hi in downs.get(a, [])):
                continue                                             # killed, stopped or router down
            if arr["c:cmd_rx"][i1] < arr["c:cmd_rx"][i0]:
                continue                                             # restarted: counters reset
            judged += 1
            got_f = sum(arr[f"c:{k}"][i1] - arr[f"c:{k}"][i0] for k in FORGED_REASONS)
            got_r = sum(arr[f"c:{k}"][i1] - arr[f"c:{k}"][i0] for k in REPLAY_REASONS)
            if got_f < nf or got_r < nr:
                missed.append({"agent": a, "t": tf, "forged": nf, "rejected_forged": int(got_f), "replayed": nr,
                               "rejected_replayed": int(got_r)})
    rejected = {k: sum(c.get(k, 0) for c in run.counters.values()) for k in
                ("cmd_rejected_bad_signature", "cmd_rejected_replayed", "cmd_rejected_expired",
                 "cmd_rejected_unsigned", "cmd_rejected_malformed", "cmd_rejected_unknown_key")}
    applied = sum(c.get("cmd_applied", 0) for c in run.counters.values())
    sent_both = n_forged > 0 and n_replayed > 0
    passed = not bad and sent_both and judged > 0 and not missed
    summary = (f"{len(bad)} agents ran an unauthorised (α, mode); {n_forged} forged and {n_replayed} replayed "
               f"commands sent, {len(missed)} of {judged} agent×burst judgements missed a rejection; rejections "
               f"{ {k.removeprefix('cmd_rejected_'): v for k, v in rejected.items() if v} }, {applied} applied")
    if not sent_both:
        summary += " — the run sent no forged and replayed commands to judge (nemesis fault 'forge')"
    return Verdict("command_safety", passed, summary, {"violations": bad[:20], "rejected": rejected,
                                                      "forged_sent": n_forged + n_replayed, "forged": n_forged,
                                                      "replayed": n_replayed, "judged": judged,
                                                      "missed": missed[:20], "applied": applied})


def check_liveness(run: Run, sc: FleetScenario) -> Verdict:
    gap_max = sc.checkers.liveness_gap_s
    grace = 6.0   # reconnect after a router restart / restart of a process
    downs = expected_down(run)
    worst, failures = 0.0, []
    for a, arr in run.tm.items():
        t = np.concatenate([[0.0], arr["t_run"][arr["t_run"] >= 0], [run.duration]])
        iv = downs.get(a, [])
        start_t = arr["t_run"][0] if arr["t_run"].size else run.duration
        for x, y in zip(t[:-1], t[1:]):
            if y - x <= gap_max:
                continue
            mid_excused = any(lo - gap_max <= x and y <= hi + grace + gap_max or (lo <= y and x <= hi + grace)
                              for lo, hi in iv)
            if x < start_t or mid_excused:
                continue
            worst = max(worst, y - x)
            failures.append({"agent": a, "from": float(x), "to": float(y)})
    passed = not failures
    return Verdict("liveness", passed, f"{len(failures)} unexpected silences > {gap_max:g} s"
                   + (f", longest {worst:.1f} s" if failures else ""), {"failures": failures[:20]})


# events that change who sends to whom, or interrupt the transport: reconciliation windows end there
BREAKS = ("process_kill", "process_stop", "process_cont", "process_start", "join", "leave", "neighbours")


def _neighbour_lists(run: Run, t: float) -> dict[str, set[str]]:
    """Each agent's neighbour list at ``t``: its configuration, then the harness's run-time changes."""
    nb = {a: set(c.get("neighbours", [])) for a, c in run.agents.items()}
    for e in run.events_of("neighbours"):
        if e["t_run"] <= t and e["agent"]:
            nb[e["agent"]] = set(e["detail"]["nbrs"])
    return nb


def reconcile_windows(run: Run, sc: FleetScenario) -> list[dict]:
    """Frames sent against frames received, per window free of :data:`BREAKS` (the module doc, ``accounting``)."""
    period = 1.0 / sc.telemetry_hz
    lead, lag = max(6.0, 2 * period), 0.5      # reconnection after a restart; frames in flight
    # packets really lost in the network (emulated hosts) are lost before any counter sees them:
    # only windows clear of packet-level faults reconcile fleet-wide
    net = [(lo, hi) for lo, hi, name in fault_windows(run) if name in NET_FAULTS]
    cuts = sorted({0.0, run.duration, *(e["t_run"] for e in run.events if e["kind"] in BREAKS),
                   *(t for w in net for t in w)})
    proc_of: dict[str, str] = {}
    for e in run.events_of("process_start"):
        for a in e["detail"].get("agents", []):
            proc_of[a] = e["detail"]["process"]
    rows = []
    for x, y in zip(cuts[:-1], cuts[1:]):
        # both ends need reports around them: no window end within a report period of the run's end
        A, B = max(x, 0.0) + lead, min(y - lag, run.duration - 1.5 * period)
        if B - A < max(4 * period, 5.0) or any(lo < y and x < hi for lo, hi in net):
            continue
        # the agents reporting around both ends (a stopped or dead one does not, and is not counted)
        alive = [a for a, arr in run.tm.items() if arr["t_run"].size
                 and np.any((arr["t_run"] <= A) & (arr["t_run"] >= A - 1.5 * period))
                 and np.any((arr["t_run"] >= B) & (arr["t_run"] <= B + 1.5 * period))]
        if not alive:
            continue
        live = set(alive)
        # a neighbour not seen at both ends (reconnecting, dead, or its reports lost) may have sent
        # frames nobody can count: only receivers whose every neighbour is in the balance take part
        nb = _neighbour_lists(run, A)
        receivers = [i for i in alive if nb.get(i, set()) <= live]
        listeners = {a: 0 for a in alive}
        for i in receivers:
            for j in nb.get(i, ()):
                if j in listeners:
                    listeners[j] += 1
        sent = recv = 0.0
        shed: dict[str, float] = {}
        for a in alive:
            arr = run.tm[a]
            sent += (counter_at(arr, "tx_gossip", B) - counter_at(arr, "tx_gossip", A)) * listeners[a]
            w = proc_of.get(a, a)
            shed[w] = max(shed.get(w, 0.0), counter_at(arr, "worker_rx_overload", B) - counter_at(arr, "worker_rx_overload", A))
        for i in receivers:
            recv += counter_at(run.tm[i], "rx_gossip", B) - counter_at(run.tm[i], "rx_gossip", A)
        # Interpolating a counter between two reports errs by up to the frames of one report period
        # (k rounds) times the agent's links, either way and independently from agent to agent: the
        # sums err by ~k·sqrt(Σ (1 + in + out)²); 4 of those, plus 0.2 % for frames in flight. A
        # frame shed by an overloaded worker may have had every hosted listener.
        k = max(1.0, 1.0 / (sc.gossip_period_s * sc.telemetry_hz))
        rx_set = set(receivers)
        links = [1 + len(nb.get(a, set()) & live) * (a in rx_set) + listeners[a] for a in alive]
        slack = 4.0 * k * math.sqrt(sum(x * x for x in links)) + sc.checkers.accounting_slack + 0.002 * sent
        shed_allow = sum(shed.values()) * max(listeners.values(), default=0)
        ok = -slack <= sent - recv <= slack + shed_allow
        rows.append({"from": A, "to": B, "agents": len(alive), "receivers": len(receivers), "sent": round(sent), "received": round(recv),
                     "missing": round(sent - recv), "slack": round(slack + shed_allow), "passed": bool(ok)})
    return rows


def check_accounting(run: Run, sc: FleetScenario) -> Verdict:
    slack = sc.checkers.accounting_slack
    bad, tot = [], {"rx": 0, "dup": 0, "invalid": 0, "nemesis": 0, "accepted": 0, "pending": 0, "tx": 0}
    for a, c in run.counters.items():
        rx, dup = c.get("rx_gossip", 0), c.get("inj_dup", 0)
        # rx_dropped also counts dropped ctl frames: every ctl frame is applied or dropped
        ctl_dropped = max(c.get("rx_ctl", 0) - c.get("ctl_faults", 0) - c.get("nbr_list_changes", 0), 0)
        inv = c.get("rx_dropped", 0) - ctl_dropped
        nem = c.get("inj_drop", 0) + c.get("inj_partition", 0)
        acc = c.get("gossip_accepted", 0)
        pending = rx + dup - inv - nem - acc
        tot["rx"] += rx
        tot["dup"] += dup
        tot["invalid"] += inv
        tot["nemesis"] += nem
        tot["accepted"] += acc
        tot["pending"] += pending
        tot["tx"] += c.get("tx_gossip", 0)
        if pending < 0 or pending > slack + 0.02 * max(rx, 1):
            bad.append({"agent": a, "pending": pending, "rx": rx})
    windows = reconcile_windows(run, sc)
    off = [w for w in windows if not w["passed"]]
    passed = not bad and bool(run.counters) and bool(windows) and not off
    sent, got = sum(w["sent"] for w in windows), sum(w["received"] for w in windows)
    return Verdict("accounting", passed,
                   f"received {tot['rx']} + duplicated {tot['dup']} = dropped by the agent (invalid, stale) {tot['invalid']} + dropped by the nemesis {tot['nemesis']}"
                   f" + accepted {tot['accepted']} + in flight {tot['pending']}; {len(bad)} agents off; "
                   f"sent × listeners {sent} vs received {got} over {len(windows)} undisturbed windows, "
                   f"{len(off)} off" + ("" if windows else " (no window long enough to reconcile)"),
                   {"totals": tot, "bad": bad[:20], "windows": windows})
