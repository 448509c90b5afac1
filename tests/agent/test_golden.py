"""Golden vectors: the agent's law path reproduces the population simulator bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge_agent.law import LawConfig
from edge_agent.lawpath import LawRunner

GOLDEN = sorted((Path(__file__).parent.parent / "golden").glob("da_*.json"))


@pytest.mark.parametrize("path", GOLDEN, ids=[p.stem for p in GOLDEN])
def test_agent_law_path_matches_golden(path: Path) -> None:
    g = json.loads(path.read_text())
    cfg = LawConfig(**g["config"])
    runners = [LawRunner(c["P"], c["R"], c["C"], c["Ta"], c["Ts"], c["delta"], c["d"], c["f_nat"], c["T0"],
                         c["theta0"], cfg) for c in g["tcls"]]
    expected = g["expected"]["s"]
    n_samples = 0
    for i, tick in enumerate(g["ticks"]):
        for j, (r, c) in enumerate(zip(runners, g["tcls"])):
            s = r.tick("desync", tick["t"], tick["f"][j], tick["alpha"], c["k"])
            assert s.tolist() == expected[i][j], f"{path.name}: tick {i}, TCL {j}"
            n_samples += s.size
    assert n_samples == len(g["ticks"]) * len(g["tcls"]) * cfg.samples_per_tick
    # the thermal state and phase end where the simulator's do, bit for bit
    assert [r.T for r in runners] == g["expected"]["T_end"]
    assert [r.theta for r in runners] == g["expected"]["theta_end"]
    assert [r.overrides for r in runners] == g["expected"]["overrides"]
    assert np.any([r.overrides for r in runners]) or not cfg.guard
