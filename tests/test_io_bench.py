"""The emulated room of the device path (edge_agent.io.bench): eq. (1) exact between the switches
its mock pin records, and its comfort metering in closed form."""

from __future__ import annotations

import time

import numpy as np
import pytest

from edge_agent.io.bench import Room, excursion
from edge_agent.law import step_decay, temperature_step


def numeric_excursion(T0, Teq, tau, L, lo, hi, n=200_000):
    t = np.linspace(0.0, L, n + 1)
    T = Teq + (T0 - Teq) * np.exp(-t / tau)
    exc = np.maximum(np.maximum(T - hi, lo - T), 0.0)
    return float(np.trapezoid(exc, t)), float(exc.max())


@pytest.mark.parametrize("T0,Teq", [(27.0, 35.0), (29.5, 20.0), (24.0, 35.0), (27.0, 27.2), (30.0, 29.0), (22.0, 30.0)])
def test_excursion_in_closed_form(T0, Teq):
    tau, L, lo, hi = 2880.0, 600.0, 25.5, 28.5
    area, worst = excursion(T0, Teq, tau, L, lo, hi)
    a_num, w_num = numeric_excursion(T0, Teq, tau, L, lo, hi)
    assert area == pytest.approx(a_num, rel=1e-6, abs=1e-6)
    assert worst == pytest.approx(w_num, abs=1e-9)


def test_room_integrates_each_recorded_run_exactly(tmp_path):
    """One pin, two rooms: one brought up to date once at the end, one every millisecond while
    the relay switches. Exact between the pin's recorded switches, both end at the same state;
    the runs each saw are the pin's own."""
    from gpiozero import OutputDevice

    from edge_agent.io.relay import mock_factory

    f = mock_factory()
    relay = OutputDevice(21, initial_value=False, pin_factory=f)
    try:
        lazy = Room(tmp_path / "a", "0000000b0b01", 21, P=1.66, R=2.0, C=0.4, Ta=32.0, T0=27.0, factory=f, speedup=50.0)
        busy = Room(tmp_path / "b", "0000000b0b01", 21, P=1.66, R=2.0, C=0.4, Ta=32.0, T0=27.0, factory=f, speedup=50.0)
        t0 = time.monotonic()
        lazy.sync(t0)
        busy.sync(t0)
        plan = [(0.04, True), (0.09, False), (0.12, True), (0.18, False)]
        k = 0
        while True:
            now = time.monotonic()
            if k < len(plan) and now - t0 >= plan[k][0]:
                relay.value = plan[k][1]
                k += 1
            busy.sync()
            if now - t0 > 0.22:
                break
            time.sleep(0.001)
        end = time.monotonic()
        busy.sync(end)
        lazy.sync(end)
        # the ON time is the pin's whatever the rooms' rates (their OFF time differs by the
        # moments each was made at)
        assert lazy.on_time == pytest.approx(busy.on_time, abs=1e-6) and lazy.on_time > 0
        # the ON runs are the pin's recorded ones (its timestamps: the time since the previous change)
        pin_ons = [ps.timestamp * 50.0 for prev, ps in zip(f.pin(21).states, f.pin(21).states[1:]) if prev.state]
        ons = [b[0] - a[0] for a, b in zip(lazy.edges, lazy.edges[1:]) if a[1] == 1]
        assert ons == pytest.approx(pin_ons[-2:], abs=1e-6)
        # and each room's temperature is eq. (1) over its runs, one exact step each
        for room in (lazy, busy):
            T, t_prev, s = 27.0, 0.0, 0
            for t_edge, s_new in room.edges + [(room.t, None)]:
                T = float(temperature_step(T, s, 32.0, 1.66, 2.0, step_decay(t_edge - t_prev, 2.0, 0.4)))
                t_prev, s = t_edge, s_new
            assert room.T == pytest.approx(T, abs=1e-9)
    finally:
        relay.close()


def test_a_closed_pin_draws_nothing(tmp_path):
    from gpiozero import OutputDevice

    from edge_agent.io.relay import mock_factory

    f = mock_factory()
    room = Room(tmp_path, "0000000b0b02", 22, P=1.66, R=2.0, C=0.4, Ta=32.0, T0=27.0, active_high=False,
                factory=f, speedup=100.0)
    relay = OutputDevice(22, active_high=False, initial_value=True, pin_factory=f)   # energised: the coil pulled low
    time.sleep(0.05)
    room.sync()
    assert room.on == 1 and room.on_time > 0
    relay.close()                 # an input again: the board's pull keeps the coil de-energised
    on_before = room.on_time
    time.sleep(0.05)
    room.sync()
    assert room.on == 0 and room.on_time == pytest.approx(on_before, abs=0.05 * 100 * 0.2)
