"""Golden vectors: the agent's law path reproduces the population simulator.

Every switching sample must match bit for bit. The continuous state (temperature, phase) must
match to 1e-9 °C and 1e-12 rad, the tolerance ``tests/test_law.py`` gives the simulator. numpy's
``exp`` over an array runs SIMD code on CPUs with AVX-512F and libm elsewhere, so the last ulp of a
decay factor depends on the machine that wrote the file. On an AMD EPYC (AVX2 only), temperature
28.31689376878112 was read against the file's 28.31689376878118.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge_agent.law import LawConfig
from edge_agent.lawpath import LawRunner
from tclfleet.firmware.golden import law_config as golden_law

GOLDEN = sorted((Path(__file__).parent.parent / "golden").glob("da_*.json"))


@pytest.mark.parametrize("path", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_agent_law_path_matches_golden(path: Path) -> None:
    g = json.loads(path.read_text())
    cfg = golden_law(g["config"])
    runners = [LawRunner(c["P"], c["R"], c["C"], c["Ta"], c["Ts"], c["delta"], c["d"], c["f_nat"], c["T0"],
                         c["theta0"], cfg) for c in g["tcls"]]
    expected = g["expected"]["s"]
    n_samples = 0
    for i, tick in enumerate(g["ticks"]):
        for j, (r, c) in enumerate(zip(runners, g["tcls"])):
            mode, fn = _mode(tick, j)
            s = r.tick(mode, tick["t"], tick["f"][j], tick["alpha"], c["k"], fn)
            assert s.tolist() == expected[i][j], f"{path.name}: tick {i}, TCL {j}"
            n_samples += s.size
    assert n_samples == len(g["ticks"]) * len(g["tcls"]) * cfg.samples_per_tick
    # the thermal state and phase end where the simulator's do (to the last ulps of exp)
    assert_state_matches(runners, g)
    assert [r.overrides for r in runners] == g["expected"]["overrides"]
    assert np.any([r.overrides for r in runners]) or not cfg.guard
    if "lockouts" in g["expected"]:
        assert [r.lockouts for r in runners] == g["expected"]["lockouts"]
        assert [r.duty for r in runners] == g["expected"]["duty_end"]


def assert_state_matches(runners: list[LawRunner], g: dict) -> None:
    """End temperature and phase against the golden file, to the ulps ``exp`` differs in by CPU."""
    np.testing.assert_allclose([r.T for r in runners], g["expected"]["T_end"], rtol=0, atol=1e-9)
    np.testing.assert_allclose([r.theta for r in runners], g["expected"]["theta_end"], rtol=0, atol=1e-12)


def _mode(tick: dict, j: int):
    """A golden tick with duty offsets is a ``regulate`` tick whose offset is the recorded one."""
    if "dd" not in tick or tick["dd"][j] is None:
        return "desync", None     # own duty (the law returns to it if it was regulated)
    dd = tick["dd"][j]
    return "regulate", (lambda up, down: dd)


@pytest.mark.parametrize("path", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_batched_law_path_matches_golden(path: Path) -> None:
    """The worker's vectorised tick of co-hosted agents (lawpath.tick_many) gives the same bits."""
    from edge_agent.lawpath import tick_many

    g = json.loads(path.read_text())
    cfg = golden_law(g["config"])
    runners = [LawRunner(c["P"], c["R"], c["C"], c["Ta"], c["Ts"], c["delta"], c["d"], c["f_nat"], c["T0"],
                         c["theta0"], cfg) for c in g["tcls"]]
    cache: dict = {}
    slots = [c["k"] for c in g["tcls"]]
    for i, tick in enumerate(g["ticks"]):
        modes = [_mode(tick, j) for j in range(len(runners))]
        fns = [m[1] for m in modes] if modes[0][1] is not None else None   # dd is common to the 4 TCLs
        s = tick_many(runners, modes[0][0], tick["t"], tick["f"], tick["alpha"], slots, cache, tuple(map(id, runners)),
                      fns)
        assert s.T.tolist() == g["expected"]["s"][i], f"{path.name}: tick {i}"
    assert_state_matches(runners, g)
    assert [r.overrides for r in runners] == g["expected"]["overrides"]


@pytest.mark.parametrize("mode", ["free", "sync", "desync", "thermostat"])
def test_batched_equals_alone_in_every_mode(mode: str) -> None:
    from edge_agent.lawpath import tick_many

    rng = np.random.default_rng(5)
    cfg = LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2, guard=True)

    def fleet():
        from edge_agent.law import rc_from_cycle
        out = []
        r2 = np.random.default_rng(9)
        for _ in range(7):
            f, d = r2.uniform(0.0029, 0.0033), r2.uniform(0.42, 0.48)
            R, C = rc_from_cycle(f, d, 1.66, 32.0, 27.0, 3.0)
            out.append(LawRunner(1.66, float(R), float(C), 32.0, 27.0, 3.0, d, f, r2.uniform(24.0, 30.5),
                                 r2.uniform(0, 6.28), cfg))
        return out
    alone, batch = fleet(), fleet()
    slots = list(range(7))
    for i in range(300):
        f = list(rng.uniform(0.0029, 0.0033, 7))
        s1 = np.stack([r.tick(mode, 10.0 * i, fi, 0.9, k) for r, fi, k in zip(alone, f, slots)], axis=1)
        s2 = tick_many(batch, mode, 10.0 * i, f, 0.9, slots)
        assert np.array_equal(s1, s2)
    assert [r.T for r in alone] == [r.T for r in batch] and [r.theta for r in alone] == [r.theta for r in batch]
    assert [r.overrides for r in alone] == [r.overrides for r in batch]
