"""The free thermostat fleet, several control ticks per numpy pass.

A plain thermostat (``law = "hysteresis"``) has no control tick: the tick only batches samples,
and :func:`edge_agent.law.hysteresis_tick_events` spends each one on a dozen whole-fleet numpy
passes. At N = 1,000 and a 10-s tick those passes, ~80 µs a tick of call overhead, are the
whole run (0.6 s of a 24-h day, against 0.1 s at a 100-s tick). When nothing but eq. (1) moves the
fleet (constant ambient, no controller moving set points) the event tick's closed form holds over
any span in which no TCL switches twice: :class:`FreeThermostatChunks` advances ``K`` ticks at
once, ``K`` ticks being shorter than every natural ON and OFF run (0.9 × the shortest, the event
engine's own bound for one tick), and gives the simulator what its per-tick loop would have had:

* the aggregate power of every sample, eq. (2) — each TCL switches at most once in the chunk, at
  the first sample reading beyond its threshold, ``j* = ⌊ln((thr − T_eq)/(T_0 − T_eq)) / log_decay⌋ + 1``;
* the temperature at every tick start (the comfort tallies read them; a ``K × N`` pass), exact
  two-segment updates of eq. (1), the tick's own (:func:`edge_agent.law.tick._two_segment_temperature`);
* the state at the chunk's end (``T``, ``s``, ``held``).

The results are the event tick's up to rounding: its temperature is carried tick by tick, this
one's in one step from the chunk start, so a crossing that falls within rounding (~1e-12 samples) of
a sample boundary may move by one sample — what the event engine may do against the reference
stepping, and what the tests bound.

References
----------
Eq. (1), (2) of the paper (``../shared/paper``): the thermal model and the aggregate power.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from edge_agent.law.state import TCLParams, TCLState
from edge_agent.law.tick import _Sub, _two_segment_temperature


def chunk_ticks(out_every: int, h: float, shortest_run_s: float) -> int:
    """Ticks per chunk: the largest divisor of ``out_every`` (so every output row falls on a
    chunk start) whose span stays under 0.9 × the shortest natural run (one switch at most)."""
    best = 1
    for k in range(1, out_every + 1):
        if out_every % k == 0 and k * h < 0.9 * shortest_run_s:
            best = k
    return best


class FreeThermostatChunks:
    """Chunks of ``K`` ticks of ``m`` samples of a free thermostat fleet (module docstring)."""

    def __init__(self, p: TCLParams, m: int, log_decay: NDArray[np.float64]) -> None:
        self.p, self.m, self.log_decay = p, int(m), log_decay

    def advance(self, st: TCLState, ticks: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Advance ``st`` by ``ticks`` ticks. Returns the power of every sample, kW, shape
        ``(ticks·m,)``, and the temperature at every tick start, °C, shape ``(ticks, N)``."""
        p, m, ld = self.p, self.m, self.log_decay
        L = ticks * m
        T0 = st.T
        # a crossing at the previous chunk's end: the switch flips as this one starts (the tick's rule)
        s0 = np.where(T0 > p.Tmax, 1, np.where(T0 < p.Tmin, 0, st.s)).astype(np.int8)
        on = s0 == 1
        Teq = np.where(on, p.Teq_on, p.Ta)
        thr = np.where(on, p.Tmin, p.Tmax)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = (thr - Teq) / (T0 - Teq)
            jcross = np.where(x > 0, np.log(np.where(x > 0, x, 1.0)) / ld, np.inf)
        j = np.floor(jcross) + 1
        j = np.where(np.isfinite(j), np.clip(j, 1, L + 1), L + 1).astype(np.int64)
        sw = np.nonzero(j < L)[0]
        power = np.full(L, float(p.P @ s0))
        starts = np.arange(ticks) * m                                   # tick starts, samples into the chunk
        Tk = Teq + (T0 - Teq) * np.exp(np.multiply.outer(starts, ld))   # held switch: one segment
        T_end = Teq + (T0 - Teq) * np.exp(L * ld)
        held = np.where(s0 != st.s, L, st.held + L)
        s_end = s0
        if sw.size:
            js, s_a = j[sw], s0[sw]
            s_b = 1 - s_a
            power += np.cumsum(np.bincount(js, weights=p.P[sw] * (s_b - s_a), minlength=L)[:L])
            sub, lds = _Sub(p, sw), ld[sw]
            # eq. (1) in two exact segments, the event tick's own update, at the chunk's end and
            # (broadcast over the tick starts) at every tick start past the switch
            T_end[sw] = _two_segment_temperature(T0[sw], s_a, s_b, js, L, sub, lds)
            two = _two_segment_temperature(T0[sw], s_a, s_b, js, starts[:, None], sub, lds)
            Tk[:, sw] = np.where(starts[:, None] > js[None, :], two, Tk[:, sw])
            held[sw] = L - js
            s_end = s0.copy()
            s_end[sw] = s_b
        st.T, st.s, st.held = T_end, s_end, held
        return power, Tk
