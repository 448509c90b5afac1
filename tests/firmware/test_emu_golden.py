"""Golden vectors inside the emulated Uno (float32, avr-libc math): the vector's inputs go over
the serial protocol (bridged mode, one TICK frame per control tick) and the switch samples come
back in TICK_RESULT frames."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tclfleet.firmware import GOLDEN_DIR, golden
from tclfleet.firmware import protocol as pr
from tclfleet.firmware.emulator import Emulator


@pytest.fixture(scope="module")
def emu(firmware_elf, harness):
    with Emulator(firmware_elf, harness=harness) as e:
        yield e


@pytest.mark.parametrize("name", ["da_hardware4", "da_case1_small", "da_regulation4"])
def test_golden_on_avr(emu, name):
    vec = golden.load(GOLDEN_DIR / f"{name}.json")
    n = len(vec["tcls"])
    with emu.open() as ser:
        link = pr.BoardLink(ser)
        deadline = time.monotonic() + 10
        while True:                      # the board may still be booting
            try:
                link.ping(timeout=0.5)
                break
            except pr.ProtocolError:
                assert time.monotonic() < deadline
        link.load_vector(vec)
        results = [link.tick(tk["t"], tk["alpha"], tk["f"], flags=pr.TICK_FLAG_NO_LEDS, dd=tk.get("dd"))
                   for tk in vec["ticks"]]
        masks = [r.samples for r in results]
        agents = [link.agent(i) for i in range(n)]
        stats = link.stats()
        link.set_mode(pr.MODE_STANDALONE)
    got = golden.samples_from_masks(masks, n)
    cmp = golden.compare(golden.expected_samples(vec), got)
    assert cmp.ok, cmp.as_dict()
    np.testing.assert_allclose([a["T"] for a in agents], vec["expected"]["T_end"], atol=1e-3)
    dth = np.angle(np.exp(1j * (np.array([a["theta"] for a in agents]) - vec["expected"]["theta_end"])))
    assert np.max(np.abs(dth)) < 1e-3
    assert [a["overrides"] for a in agents] == vec["expected"]["overrides"]
    assert stats["bad_crc"] == stats["bad_cobs"] == stats["bad_len"] == 0
    # the lock-out counts reported with every TICK_RESULT are the agents' own
    assert results[-1].lockouts == [a["lockouts"] for a in agents]
    if golden.has_duty(vec):
        final = {"lockouts": [a["lockouts"] for a in agents], "held": [a["held"] for a in agents],
                 "duty": [np.nan if a["duty"] is None else a["duty"] for a in agents],
                 "arc": [a["arc"] for a in agents]}
        golden.check_regulation_state(vec, final, 1e-3, exact=False)
        assert min(final["lockouts"]) > 0
    else:
        assert all(a["lockouts"] == 0 and a["duty"] is None for a in agents)


def test_regulation_golden_through_tick_one(emu):
    """The bridge's path with the duty channel: da_regulation4 replayed agent by agent with
    TICK_ONE (law mode, own slot, the vector's duty offset each tick)."""
    vec = golden.load(GOLDEN_DIR / "da_regulation4.json")
    n, m = len(vec["tcls"]), vec["config"]["samples_per_tick"]
    got = []
    with emu.open() as ser:
        link = pr.BoardLink(ser)
        link.ping(timeout=5)
        link.load_vector(vec)
        for tk in vec["ticks"]:
            for i, p in enumerate(vec["tcls"]):
                r = link.tick_one(i, "law", tk["t"], tk["alpha"], tk["f"][i], p["k"], flags=pr.TICK_FLAG_NO_LEDS,
                                  dd=tk["dd"][i])
                got.append(r["samples"])
        link.set_mode(pr.MODE_STANDALONE)
    got = np.array(got, dtype=np.int8).reshape(-1, n, m).transpose(0, 2, 1).reshape(-1, n)
    cmp = golden.compare(golden.expected_samples(vec), got)
    assert cmp.ok, cmp.as_dict()
    # the last answer is the last agent's: its lock-out count and duty in force
    assert abs(r["lockouts"] - vec["expected"]["lockouts"][n - 1]) <= 1
    assert r["duty"] == pytest.approx(vec["expected"]["duty_end"][n - 1], abs=1e-6)


def test_tick_one_matches_agent_law_runner(emu):
    """The bridge's path (TICK_ONE: one agent, its own mode and slot) against the networked
    agent's LawRunner, through every mode: free, sync, desync with slots, thermostat."""
    from edge_agent.law import LawConfig
    from edge_agent.lawpath import LawRunner

    vec = golden.load(GOLDEN_DIR / "da_case1_small.json")
    c = vec["config"]
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=c["dt"], samples_per_tick=c["samples_per_tick"], phase_mode=c["phase_mode"],
                    lock_gain=c["lock_gain"], max_rate_dev=c["max_rate_dev"], guard=c["guard"],
                    guard_margin=c["guard_margin"])
    runners = [LawRunner(p["P"], p["R"], p["C"], p["Ta"], p["Ts"], p["delta"], p["d"], p["f_nat"], p["T0"],
                         p["theta0"], cfg) for p in vec["tcls"]]
    schedule = [("free", 0.0), ("sync", 0.0), ("desync", 2 * np.pi / 6), ("thermostat", 0.0), ("desync", 1.0)]
    ref, got = [], []
    with emu.open() as ser:
        link = pr.BoardLink(ser)
        link.ping(timeout=5)
        link.load_vector(vec)
        for q, tk in enumerate(vec["ticks"]):
            mode, alpha = schedule[min(q // 80, len(schedule) - 1)]
            a = alpha if mode == "desync" else 0.0
            for i, r in enumerate(runners):
                slot = (i * 5 + q // 80) % 6
                ref.append(r.tick(mode, tk["t"], tk["f"][i], alpha, slot))
                board_mode = {"free": "free", "thermostat": "thermostat"}.get(mode, "law")
                res = link.tick_one(i, board_mode, tk["t"], a, tk["f"][i], slot, flags=pr.TICK_FLAG_NO_LEDS)
                got.append(res["samples"])
        final = [link.agent(i) for i in range(len(runners))]
        link.set_mode(pr.MODE_STANDALONE)
    n, m = len(runners), c["samples_per_tick"]

    def per_tcl(x):          # (ticks, n, m) -> (ticks * m, n)
        return np.array(x, dtype=np.int8).reshape(-1, n, m).transpose(0, 2, 1).reshape(-1, n)
    cmp = golden.compare(per_tcl(ref), per_tcl(got))
    assert cmp.ok, cmp.as_dict()
    np.testing.assert_allclose([f["T"] for f in final], [r.T for r in runners], atol=1e-3)
    assert [f["overrides"] for f in final] == [r.overrides for r in runners]


def test_board_law_regulates_like_law_runner(emu):
    """The bridge's law object in ``regulate`` mode: BoardLaw hands the agent's ``dd_fn(up, down)``
    the flexibility computed from the board's reported state and sends the offset with TICK_ONE;
    the switching equals the agent's own LawRunner (lock-out on), then the channel is released."""
    from edge_agent.lawpath import LawRunner
    from tclfleet.firmware.bridge import BoardLaw, law_config

    vec = golden.load(GOLDEN_DIR / "da_hardware4.json")
    vec = {**vec, "config": {**vec["config"], "min_on": 0.2, "min_off": 0.2, "arc_edges": "retreat"}}
    cfg = law_config(vec["config"])
    tcls = vec["tcls"]
    runners = [LawRunner(p["P"], p["R"], p["C"], p["Ta"], p["Ts"], p["delta"], p["d"], p["f_nat"], p["T0"],
                         p["theta0"], cfg) for p in tcls]
    seen: dict[str, list] = {"ref": [], "board": []}

    def dd_fn(q, who):
        def fn(up, down):
            seen[who].append((up, down))
            return 0.1 if (q // 30) % 2 == 0 else -0.1      # a square wave, independent of up/down
        return fn

    with emu.open() as ser:
        link = pr.BoardLink(ser)
        link.ping(timeout=5)
        link.load_vector(vec)

        class Conn:                       # BoardConnection's tick_one over this link, LEDs off
            def __init__(self):
                self.tcls = tcls

            def tick_one(self, idx, mode, t, alpha, f, slot, dd=None):
                return link.tick_one(idx, mode, t, alpha, f, slot, flags=pr.TICK_FLAG_NO_LEDS, dd=dd)
        laws = [BoardLaw(Conn(), i, cfg) for i in range(len(tcls))]
        ref, got = [], []
        for q, tk in enumerate(vec["ticks"][:300]):
            mode = "desync" if q < 60 else ("regulate" if q < 240 else ("desync" if q < 280 else "thermostat"))
            for i, (r, b) in enumerate(zip(runners, laws)):
                ref.append(r.tick(mode, tk["t"], tk["f"][i], np.pi / 2, i, dd_fn(q, "ref")))
                got.append(b.tick(mode, tk["t"], tk["f"][i], np.pi / 2, i, dd_fn(q, "board")))
            if q == 200:
                assert all(abs(b.duty - r.duty) < 1e-6 for r, b in zip(runners, laws))
                assert all(b.duty != p["d"] for b, p in zip(laws, tcls))
        link.set_mode(pr.MODE_STANDALONE)
    n, m = len(tcls), vec["config"]["samples_per_tick"]

    def per_tcl(x):
        return np.array(x, dtype=np.int8).reshape(-1, n, m).transpose(0, 2, 1).reshape(-1, n)
    cmp = golden.compare(per_tcl(ref), per_tcl(got))
    assert cmp.ok, cmp.as_dict()
    # the flexibility the board's state gives equals the agent's own, within float32 rounding
    # asked every regulate tick, and every desync tick for the gossiped totals (180 + 100 ticks)
    assert len(seen["ref"]) == len(seen["board"]) == 280 * n
    np.testing.assert_allclose(np.array(seen["board"]), np.array(seen["ref"]), atol=2e-3)
    assert [b.duty for b in laws] == pytest.approx([p["d"] for p in tcls], abs=1e-6)   # released: own duty
    assert [b.lockouts for b in laws] == [r.lockouts for r in runners]
    np.testing.assert_allclose([b.energy for b in laws], [r.energy for r in runners], rtol=1e-3)
