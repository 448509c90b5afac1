"""Slots balanced over a duty forecast (coordinator.slots.horizon_slots, ripple_energy)."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator.slots import balanced_slots, horizon_slots, ripple_energy


def drifting_duties(n: int, seed: int = 3, T: int = 9) -> np.ndarray:
    """Duties that fall over an evening, each TCL by its own share (its exposure and gains)."""
    rng = np.random.default_rng(seed)
    d0 = rng.uniform(0.55, 0.65, n)
    share = rng.uniform(0.6, 1.4, n)
    w = np.linspace(0.0, 1.0, T)[:, None]
    return d0[None, :] - 0.3 * w * share[None, :]


@pytest.mark.parametrize("edges", ["centred", "retreat"])
def test_ripple_energy_is_twice_the_variance_of_the_on_power_over_a_cycle(edges):
    # brute force: the ON power of eq. (2) on a fine grid of the cycle, each arc where the law's
    # arc_edges rule puts it, against the Fourier sum
    n = 40
    D = drifting_duties(n, T=3)
    P = np.random.default_rng(1).uniform(1.0, 2.0, n)
    k = np.random.default_rng(2).permutation(n)
    x = (-k) % n
    theta = np.linspace(0.0, 1.0, 200_000, endpoint=False)
    for t in range(D.shape[0]):
        shift = -(D[t] - D[0]) / 2 if edges == "centred" else -np.maximum(D[t] - D[0], 0.0)
        s = x / n + shift
        on = ((theta[:, None] - s[None, :]) % 1.0) < D[t][None, :]
        var = (on @ P).var()
        e = ripple_energy(k, D[t:t + 1] if t == 0 else np.vstack([D[0], D[t]]), P, edges=edges, harmonics=4000)
        e_t = e if t == 0 else e - ripple_energy(k, D[:1], P, edges=edges, harmonics=4000)
        assert e_t == pytest.approx(2 * var, rel=2e-3)


def test_horizon_layout_stays_balanced_where_the_moment_layout_scatters():
    n = 600
    D = drifting_duties(n)
    P = np.full(n, 1.66)
    k_moment = balanced_slots(D[0])
    k = horizon_slots(D, P, edges="centred", seed=7)
    assert sorted(k.tolist()) == list(range(n))            # a permutation of the slots
    assert np.array_equal(k, horizon_slots(D, P, edges="centred", seed=7))   # deterministic per seed
    e_moment, e = ripple_energy(k_moment, D, P), ripple_energy(k, D, P)
    # the one-moment layout is balanced at its moment, scattered by the evening
    assert ripple_energy(k_moment, D[-1:], P) > 5 * ripple_energy(k_moment, D[:1], P)
    assert e < 0.2 * e_moment, (e, e_moment)
    # and at every forecast time, not only in sum
    per_t = [ripple_energy(k, np.vstack([D[0], D[t]]), P) - ripple_energy(k, D[:1], P) for t in range(1, D.shape[0])]
    per_t_moment = [ripple_energy(k_moment, np.vstack([D[0], D[t]]), P) - ripple_energy(k_moment, D[:1], P)
                    for t in range(1, D.shape[0])]
    assert max(per_t) < 0.5 * max(per_t_moment)


def test_horizon_of_one_moment_is_the_balanced_layout():
    D = drifting_duties(50)[:1]
    assert np.array_equal(horizon_slots(D, np.ones(50)), balanced_slots(D[0]))


def test_unknown_edges_rule_is_refused():
    with pytest.raises(ValueError, match="edges"):
        horizon_slots(drifting_duties(20), np.ones(20), edges="sideways")
