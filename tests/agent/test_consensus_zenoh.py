"""Acceptance: exact averaging over real Zenoh sessions under loss, latency and jitter.

50 agents, each with its own client session to a loopback router, ring with chords, 20 % loss,
50 ± 25 ms latency (uniform jitter) injected on every receive path. Ratio consensus with running
sums must bring *every* agent within 1e-6 (relative) of the true mean; plain Laplacian averaging
(eq. (10)) under the same faults agrees on a value that is measurably off the mean.
"""

from __future__ import annotations

import numpy as np
import pytest
from agent_helpers import fleet_configs, max_rel_err, wait_for

from edge_agent import wire
from edge_agent.faults import INJECT_COUNTERS

FAULTS = {"seed": 11, "default": {"drop": 0.2, "delay_ms": 50.0, "jitter_ms": 25.0, "dist": "uniform"}}
N = 50


def _spread(agents) -> float:
    est = [a.estimate for a in agents]
    return (max(est) - min(est)) / np.mean(est)


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_ratio_exact_and_laplace_biased_under_loss_and_latency(router, worker_factory):
    cfgs, f, _ = fleet_configs(N, algorithm="ratio", faults=FAULTS, prefix="r", fleet="acc")
    truth = float(np.mean(f))
    w = worker_factory(router, "per_agent")
    agents = [w.add_agent(c) for c in cfgs]
    # bounded time (generous: 2 shared cores); typically ~6 s
    ok = wait_for(lambda: max_rel_err(agents, truth) < 1e-6, timeout=60.0, poll=0.25)
    err_ratio = max_rel_err(agents, truth)
    assert ok, f"ratio consensus did not reach 1e-6: worst relative error {err_ratio:.3e}"
    # it stays there (no drift under continued loss)
    assert wait_for(lambda: max_rel_err(agents, truth) < 1e-7, timeout=30.0, poll=0.25)
    # the faults were really injected: ~20 % of gossip frames dropped, the rest delayed
    inj = {k: sum(a.faults.counts[k] for a in agents) for k in INJECT_COUNTERS}
    rx = sum(a.counters.get("rx_gossip", 0) for a in agents)
    assert 0.15 < inj["inj_drop"] / rx < 0.25, (inj, rx)
    assert inj["inj_delay"] > 0.7 * rx
    lags = np.concatenate([np.asarray(a.lags) for a in agents])
    assert 0.040 < np.median(lags) < 2.0, np.median(lags)    # 50 ms injected + transport (+ load)
    # telemetry carries the consensus state and the injected-fault counters, and validates
    tm = wire.decode_telemetry(wire.encode_telemetry(agents[0].telemetry()))
    assert tm["cnt"]["inj_drop"] > 0 and tm["cons"]["D"] == len(cfgs[0].neighbours)
    # the law ran on every agent, co-hosted agents due together sharing one vectorised call
    ticks = sum(a.counters["ticks"] for a in agents)
    assert min(a.counters["ticks"] for a in agents) > 10 and w.errors == 0
    assert w.law_calls < ticks / 5, (w.law_calls, ticks)
    for a in list(agents):
        w.remove_agent(a.id)

    # plain Laplacian averaging, same graph, same faults, same natural frequencies
    cfgs, f2, _ = fleet_configs(N, algorithm="laplace", faults=FAULTS, prefix="l", fleet="acc2")
    assert np.array_equal(f, f2)
    agents = [w.add_agent(c) for c in cfgs]
    # Under loss the fleet's mean value random-walks away from the true mean. The walk's end point
    # can land near zero by chance (CI once saw 7e-6 against a usual 5e-4 to 2e-3), so the test
    # judges the largest drift seen while the fleet agrees, not only where it ended up.
    drift = [0.0]

    def agreed() -> bool:
        drift[0] = max(drift[0], abs(np.mean([a.estimate for a in agents]) - truth) / truth)
        return _spread(agents) < 1e-6
    assert wait_for(agreed, timeout=60.0, poll=0.25), _spread(agents)
    bias = abs(np.mean([a.estimate for a in agents]) - truth) / truth
    print(f"ratio worst error {err_ratio:.2e}; laplace agreed (spread {_spread(agents):.1e}) with bias {bias:.2e}, "
          f"largest drift of the mean {drift[0]:.2e}")
    assert drift[0] > 1e-5, f"Laplacian averaging under loss should not conserve the mean; drift {drift[0]:.2e}"
    assert drift[0] > 100 * err_ratio
