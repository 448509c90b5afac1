"""A coordinator that will regulate lays out balanced slots when it first desynchronises the
fleet (so the phases have settled on them before the first signal frame); one that only
desynchronises keeps the paper's contiguous slots. Real Zenoh on loopback."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.zenoh_net import client_factory

from coordinator.regsignal import parse_signal
from coordinator.regulate import LiveRegulator
from coordinator.service import Coordinator
from coordinator.service_config import CoordinatorConfig
from coordinator.slots import assign_slots, balanced_slots
from edge_agent.config import AgentConfig
from edge_agent.fleetkeys import generate_key
from edge_agent.worker import Worker
from tclfleet.fleet.procs import wait_until as wait_for

N = 8


@pytest.mark.timeout(90)
@pytest.mark.parametrize("regulating", [True, False])
def test_balanced_slots_from_the_first_desync_of_a_regulating_coordinator(fresh_router, regulating):
    ep = fresh_router
    client = client_factory(ep)
    key = generate_key("hmac-sha256", kid="lay")
    fleet = f"lay{int(regulating)}"
    reg = LiveRegulator(parse_signal("pjm"), capacity_frac=0.1) if regulating else None
    d = np.linspace(0.30, 0.60, N)[[3, 7, 0, 5, 1, 6, 2, 4]]        # ids a0.. get mixed duties
    w = Worker(client, session_mode="shared").start()
    coord = None
    try:
        coord = Coordinator(CoordinatorConfig(fleet=fleet, key=key, speedup=50.0, mode="sync", ttl_s=20.0,
                                              resign_every_s=1.0), client, regulator=reg).start()
        ids = [f"a{i}" for i in range(N)]
        for i, a in enumerate(ids):
            w.add_agent(AgentConfig(id=a, fleet=fleet, neighbours=[], d=float(d[i]), speedup=50.0,
                                    command_key=key.secret, command_kid=key.kid, telemetry_hz=4.0))
        assert wait_for(lambda: len(coord.view.live) == N and len(coord.view.info) == N, 20)
        coord.set_mode("desync")
        order = sorted(ids)
        want = ({a: int(k) for a, k in zip(order, balanced_slots(np.array([d[ids.index(a)] for a in order])))}
                if regulating else assign_slots({}, order))
        assert wait_for(lambda: coord.view.slots == want, 10), (coord.view.slots, want)
        if regulating:
            assert want != assign_slots({}, order)              # the layout really differs
            coord.set_mode("regulate")                          # and regulation keeps it
            assert wait_for(lambda: coord.view.commands > 3, 10)
            assert coord.view.slots == want
    finally:
        if coord is not None:
            coord.stop()
        w.stop()


@pytest.mark.timeout(90)
def test_slot_hold_runs_on_fleet_time(fresh_router):
    """The hold is counted in fleet seconds (coordinator.slots, *Short absences*): at 50x a
    150-fleet-s hold keeps an absent agent's slot for 3 wall s, then the layout compacts. A hold
    counted in wall seconds would keep the gap for 150 s, four TCL cycles of ripple at 50x."""
    ep = fresh_router
    client = client_factory(ep)
    key = generate_key("hmac-sha256", kid="hold")
    w = Worker(client, session_mode="shared").start()
    coord = None
    try:
        coord = Coordinator(CoordinatorConfig(fleet="hold", key=key, speedup=50.0, mode="desync", ttl_s=20.0,
                                              resign_every_s=0.5, slot_hold_s=150.0), client).start()
        ids = [f"a{i}" for i in range(N)]
        for a in ids:
            w.add_agent(AgentConfig(id=a, fleet="hold", neighbours=[], speedup=50.0,
                                    command_key=key.secret, command_kid=key.kid, telemetry_hz=4.0))
        assert wait_for(lambda: len(coord.view.slots) == N, 20), coord.view.slots
        first = dict(coord.view.slots)
        gone = min(ids, key=first.get)                  # slot 0's holder: its slot is a real gap
        w.remove_agent(gone)
        assert wait_for(lambda: gone not in coord.view.slots, 10)
        held = dict(coord.view.slots)
        # held: the survivors keep their slots and α still tiles N slots
        assert held == {a: k for a, k in first.items() if a != gone} and coord.slot_book.n_layout == N
        assert wait_for(lambda: coord.slot_book.compactions == 1, 15), coord.slot_book.away
        assert sorted(coord.view.slots.values()) == list(range(N - 1))
    finally:
        if coord is not None:
            coord.stop()
        w.stop()
