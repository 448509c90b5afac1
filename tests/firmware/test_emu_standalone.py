"""The emulated board in standalone mode: the paper's hardware run on four LEDs, then the
regulation phase (18–30 s: a common duty offset through the duty channel, lock-out on), judged
from the pin log in simulated time (never wall time)."""

from __future__ import annotations

import numpy as np
import pytest

from tclfleet.firmware import GOLDEN_DIR, gen, golden
from tclfleet.firmware.emulator import F_CPU, LED_PINS, Emulator, busy_windows, led_samples

DT_NS = 10_000_000          # 10 ms samples (da_hardware4: dt = 0.01 s, m = 5)
N_GOLDEN = 1800             # the vector's 360 ticks = 18 s
REG = gen.REGULATION        # the 4th phase: regulation, 18 s to 30 s
N_SAMPLES = int(round((REG["t_end"] + 1.0) / 0.01))    # and one second after it
LOCKOUT = int(round(REG["min_on"] / 0.01))             # samples (min_on = min_off)
VEC = golden.load(GOLDEN_DIR / "da_hardware4.json")
P = np.array([p["P"] for p in VEC["tcls"]])


@pytest.fixture(scope="module")
def run(firmware_elf, harness, tmp_path_factory):
    wd = tmp_path_factory.mktemp("standalone")
    emu = Emulator(firmware_elf, harness=harness, sim_seconds=N_SAMPLES * 0.01 + 0.3, vcd=wd / "leds.vcd", workdir=wd)
    emu.start()
    emu.wait(timeout=180)
    s, origin = led_samples(emu.events, DT_NS, N_SAMPLES)
    return emu, np.array(s, dtype=np.int8), origin


def window(s, a, b):
    return s[int(round(a / 0.01)):int(round(b / 0.01))]


def rising(col):
    return np.nonzero((col[1:] == 1) & (col[:-1] == 0))[0] + 1


def test_ran_for_the_simulated_time(run):
    emu, s, origin = run
    assert emu.end_ns >= (N_SAMPLES * 0.01 + 0.3) * 1e9
    assert 0 < origin < 50e6, "LED output starts within 50 ms of reset"
    vcd = (emu.workdir / "leds.vcd").read_text()
    assert all(p in vcd for p in LED_PINS)


def test_edges_on_the_sample_grid(run):
    """Every LED edge falls on the 10 ms sample grid (simulated time, ±50 us)."""
    emu, s, origin = run
    edges = [e for e in emu.events if e.pin in LED_PINS and e.ns >= origin]
    assert len(edges) > 100
    off = np.array([(e.ns - origin + DT_NS // 2) % DT_NS - DT_NS // 2 for e in edges])
    assert np.max(np.abs(off)) < 50_000, np.max(np.abs(off))


def test_leds_match_python_simulation(run):
    """Same four agents, same schedule: the LED sequence equals the Python law's within the
    float32 tolerance, and so does the aggregate power."""
    _, s, _ = run
    ref = golden.expected_samples(VEC)
    cmp = golden.compare(ref, s[:N_GOLDEN])
    assert cmp.ok, cmp.as_dict()
    p_led, p_ref = s @ P, ref @ P
    for a, b in [(0, 6.25), (6.25, 12), (12, 18)]:
        wl, wr = window(p_led, a, b), window(p_ref, a, b)
        assert abs(wl.mean() - wr.mean()) <= 0.01 * P.sum()
        assert abs(wl.std() - wr.std()) <= 0.02 * P.sum()


def test_random_phase(run):
    """0–6.25 s: each LED at its own natural frequency, not synchronised."""
    _, s, _ = run
    w = window(s, 0, 6.25)
    assert np.mean((w == w[:, :1]).all(axis=1)) < 0.5
    periods = np.array([np.diff(rising(w[:, i])).mean() * 0.01 for i in range(4)])
    f_nat = np.array([p["f_nat"] for p in VEC["tcls"]])
    np.testing.assert_allclose(periods, 1 / f_nat, rtol=0.06)
    assert periods.max() / periods.min() > 1.1


def test_synchronised_phase(run):
    """6.25–12 s: consensus on f with α = 0 — the LEDs switch together (after ~2 s to converge)."""
    _, s, _ = run
    w = window(s, 8, 12)
    assert np.mean((w == w[:, :1]).all(axis=1)) > 0.85
    assert (w @ P).std() > 0.35 * P.sum()          # the aggregate swings between 0 and all-on
    periods = [np.diff(rising(w[:, i])).mean() for i in range(4)]
    assert max(periods) - min(periods) <= 1.0        # same frequency (samples)


def test_desynchronised_phase(run):
    """From 12 s: α = π/2 — LED k leads LED 0 by k quarter periods; the aggregate is flat."""
    _, s, _ = run
    w = window(s, 14, 18)
    assert np.mean((w == w[:, :1]).all(axis=1)) < 0.05
    assert (w @ P).std() < 0.2 * P.sum()
    sync_std = (window(s, 8, 12) @ P).std()
    assert (w @ P).std() < 0.3 * sync_std
    T = np.diff(rising(w[:, 0])).mean()
    r0 = rising(w[:, 0])[0]
    for k in range(1, 4):
        rk = rising(w[:, k])
        lead = (r0 - rk[np.argmin(np.abs(rk - r0))]) % T
        assert abs(lead - k * T / 4) < 0.05 * T, (k, lead, T)


def test_loop_budget(run):
    """A control tick (4 agents × 5 samples) takes well under its 50 ms period."""
    emu, _, _ = run
    cycles = [b - a for a, b in busy_windows(emu.events)]
    assert len(cycles) >= 360
    assert max(cycles) < 0.25 * 0.05 * F_CPU


def test_phase_transitions_at_the_right_times(run):
    """In simulated time from the first sample: never synchronised before 6.25 s, synchronised
    (1 s windows with the four LEDs equal ≥ 90 % of the time) within 2 s after consensus starts,
    and desynchronised (< 10 %) within 1 s after α = π/2 at 12 s — as in the paper's figure."""
    _, s, _ = run
    eq = (s == s[:, :1]).all(axis=1).astype(float)
    w = 100                                            # 1 s of 10 ms samples
    roll = np.convolve(eq, np.ones(w) / w, mode="valid")
    t = np.arange(roll.size) * 0.01                    # window start, s
    assert roll[t + 1.0 <= 6.25].max() < 0.8           # random: no synchronised second before 6.25 s
    t_sync = t[np.argmax(roll > 0.9)]
    assert 6.25 <= t_sync <= 8.25, t_sync
    assert roll[(t >= t_sync) & (t + 1.0 <= 12.0)].min() > 0.85
    after = t >= 12.0
    t_desync = t[after][np.argmax(roll[after] < 0.1)]
    assert 12.0 <= t_desync <= 13.0, t_desync
    assert roll[t >= t_desync].max() < 0.2


def test_regulation_phase_matches_python_simulation(run):
    """All four phases against the Python law running the same schedule (gen.standalone_reference:
    the duty offsets through set_duty, the lock-out on from 18 s), within the float32 tolerance."""
    _, s, _ = run
    ref = gen.standalone_reference(N_SAMPLES // 5)
    cmp = golden.compare(ref, s)
    assert cmp.ok, cmp.as_dict()


def test_regulation_follows_the_signal(run):
    """18–30 s: the fraction of LED-ON time per second rises and falls with r (correlation > 0.8),
    around the fleet's own mean duty by about amplitude · r; after 30 s the LEDs are back at their
    own duty."""
    _, s, _ = run
    r = np.array(REG["r_percent"]) / 100.0
    seg = REG["segment_s"]
    on = np.array([window(s, REG["t_start"] + k * seg + 0.2, REG["t_start"] + (k + 1) * seg).mean()
                   for k in range(r.size)])
    assert np.corrcoef(on, r)[0, 1] > 0.8, (on, r)
    d = np.mean([p["d"] for p in VEC["tcls"]])
    np.testing.assert_allclose(on, d + REG["amplitude"] * r, atol=0.04)
    assert on[np.argmax(r)] - on[np.argmin(r)] > REG["amplitude"]      # a real swing, both ways
    assert abs(window(s, REG["t_end"] + 0.2, REG["t_end"] + 1.0).mean() - d) < 0.06
    # the aggregate stays flat-ish while it moves: the LEDs are still desynchronised
    w = window(s, REG["t_start"], REG["t_end"])
    assert np.mean((w == w[:, :1]).all(axis=1)) < 0.05


def test_no_run_shorter_than_the_lockout(run):
    """In every phase, no LED ON or OFF run between two of its switches is shorter than the
    lock-out (0.2 s = 20 samples) minus one sample."""
    _, s, _ = run
    for i in range(s.shape[1]):
        edges = np.nonzero(s[1:, i] != s[:-1, i])[0] + 1
        runs = np.diff(edges)                     # whole runs only: after the first switch, before the last
        assert runs.size > 40
        assert runs.min() >= LOCKOUT - 1, (i, runs.min(), edges[np.argmin(runs)] * 0.01)
