"""Compiled event ticks for the population simulator (numba): the same law, one pass per tick.

:func:`edge_agent.law.da_tick_events` and :func:`edge_agent.law.hysteresis_tick_events` are the
readable numpy forms of the event engine. Profiled at the paper's control tick (h = 10 s,
``cProfile`` of ``benchmarks/bench_simulator.py``'s DA workload), a tick costs ~70 numpy calls:
at N = 10³ their fixed call overhead is the whole cost (≈ 300 µs a tick), at N ≥ 10⁴ it is the
memory traffic of as many temporaries of N doubles. The kernels below run the *same* arithmetic
— term for term and in the same order, so every sample's switch is the numpy engine's (and the
reference :func:`edge_agent.law.da_tick`'s) — as one loop over TCLs per tick, with no temporary.

What may differ is the last bit of a transcendental: numba calls the C library's ``sin``,
``exp`` and ``log`` where numpy may use its own SIMD versions. A switch decided by that last
bit would need ``sin θ − s0`` within ~1e-16 of 0 at a sample; the tests in
``tests/test_sim_kernels.py`` check the kernels against the reference tick sample by sample,
and ``benchmarks/bench_simulator.py`` counts identical samples on every row.

numba is part of the ``[sim]`` extra. Without it (or with ``TCLFLEET_NUMBA=0``) the
simulator runs the numpy event engine of :mod:`edge_agent.law.tick`: :data:`AVAILABLE` says
which. The kernels are compiled on first use and cached beside this file (``cache=True``).

Start-up is what a compiled kernel costs a short run: importing numba and loading the cached
kernels takes ~0.9 s of a process here (numba initialises its whole CPU target), about what the
numpy engine spends on 10⁷ TCL-ticks. :func:`worth_it` therefore uses the kernels once they are
loaded in the process, or for runs of at least :data:`MIN_TCL_TICKS`; ``TCLFLEET_NUMBA=1`` forces
them, ``=0`` forbids them. numba is imported only then: a short ``tclfleet simulate`` never pays it.
"""

from __future__ import annotations

import importlib.util
import math
import os

import numpy as np
from numpy.typing import NDArray

from edge_agent.law import LawConfig, TCLParams, TCLState
from edge_agent.law.switching import duty_bias
from edge_agent.law.tick import phase_clock

_FORCE = os.environ.get("TCLFLEET_NUMBA", "").strip()
if _FORCE not in ("", "0", "1"):   # an unknown value is an error, not silently "auto" (tclfleet.cli checks it first)
    raise ValueError(f"environment variable TCLFLEET_NUMBA={_FORCE!r}: unknown value; use one of 0, 1 "
                     f"(0 forbids the compiled simulator kernels, 1 forces them), or leave it unset")
#: numba is installed and not forbidden (``TCLFLEET_NUMBA=0``); found without importing it
AVAILABLE = _FORCE != "0" and importlib.util.find_spec("numba") is not None
#: a run of at least this many TCL-ticks (N × control ticks) pays for loading the kernels
MIN_TCL_TICKS = 10_000_000
_compiled: dict[str, object] = {}


def worth_it(n_tcl_ticks: int) -> bool:
    """Whether a run of ``n_tcl_ticks`` should use the compiled kernels (see the module docstring)."""
    if not AVAILABLE:
        return False
    return bool(_compiled) or _FORCE == "1" or n_tcl_ticks >= MIN_TCL_TICKS


def load() -> dict[str, object]:
    """The compiled kernels by name (numba is imported, and they are compiled or loaded from its
    cache, on the first call)."""
    global _temperature
    if not _compiled:
        from numba import njit

        # the kernels call the compiled helper: numba resolves the module global when it compiles them
        _temperature = njit(cache=True, nogil=True)(_temperature_py)
        for name, fn in (("da", _da_tick_kernel), ("hysteresis", _hysteresis_tick_kernel)):
            _compiled[name] = njit(cache=True, nogil=True)(fn)
    return _compiled


TWO_PI = 2.0 * np.pi
HALF_PI = 0.5 * np.pi
PI = np.pi


def _temperature_py(Ti, s_start, js, m, Teq_on, Ta, log_decay, decay_m):
    """One TCL's temperature at the end of a tick of ``m`` samples starting in state ``s_start``
    from ``Ti``: one exact segment, or two when it switches at sample ``js < m``
    (tick._two_segment_temperature). Returns (T, state at the end)."""
    Teq_a = Teq_on if s_start == 1 else Ta
    if js < m:
        s_end = 1 - s_start
        Teq_b = Teq_on if s_end == 1 else Ta
        mid = Teq_a + (Ti - Teq_a) * math.exp(js * log_decay)
        return Teq_b + (mid - Teq_b) * math.exp((m - js) * log_decay), s_end
    return Teq_a + (Ti - Teq_a) * decay_m, s_start


_temperature = _temperature_py   # replaced by its compiled form in load()


def _da_tick_kernel(T, s, theta, f, guard, overrides, held, lockouts, duty, s0, arc, use_arc, k,
                    Tmin, Tmax, Teq_on, Ta, P, log_decay, decay_m, t, alpha, m, dt,
                    guard_on, margin, absolute, gain, max_dev, cycle_factor, lockout, on_min, off_min,
                    clock, use_clock, h, power):
    """One DA tick (eq. (11), (1)) for every TCL, in place; ``power`` (m,) receives P_agg, kW.

    Line for line the arithmetic of ``_tick_start``, ``da_tick_events``, ``_switch_once`` and
    ``_locked_out_events`` in :mod:`edge_agent.law.tick` (see those for the why)."""
    n = T.size
    base_p = 0.0
    dp = np.zeros(m + 1)
    for i in range(n):
        Ti = T[i]
        # comfort guard at the tick boundary (comfort.guard_update)
        g = 0
        if guard_on:
            g = guard[i]
            if g == 1 and Ti <= Tmax[i]:
                g = 0
            if g == -1 and Ti >= Tmin[i]:
                g = 0
            hot = Ti > Tmax[i] + margin
            cold = Ti < Tmin[i] - margin
            if g == 0 and (hot or cold):
                overrides[i] += 1
                g = 1 if hot else -1
        guard[i] = g
        # phase rate (switching.locked_phase_rate) or the absolute phase of eq. (11)
        fr = f[i] if cycle_factor == 1.0 else f[i] * cycle_factor
        th0 = theta[i]
        # the slot phase's clock: 2π f t, or the integrated clock (tick.phase_clock), advanced here
        ref = clock[i] if use_clock else TWO_PI * fr * t
        if use_clock:
            adv = TWO_PI * fr * h
            xc = clock[i] + adv
            if adv < TWO_PI:
                if xc >= TWO_PI:
                    xc = xc - TWO_PI
            else:
                xc = xc % TWO_PI
            clock[i] = xc
        if absolute:
            target = ref + alpha * k[i]
            th0 = target % TWO_PI
            omega = TWO_PI * fr
        else:
            base = TWO_PI * fr
            err = (ref + alpha * k[i] - th0 + PI) % TWO_PI - PI
            u = gain * err
            lo = -max_dev * base
            hi = max_dev * base
            if u < lo:
                u = lo
            if u > hi:
                u = hi
            omega = base + u
        inc = omega * dt
        # duty channel (state.duty_and_phase)
        d = duty[i]
        b = s0[i]
        th = th0
        if use_arc:
            th = th0 - arc[i]
            if th < 0.0:
                th = th + TWO_PI
        s_law = 1 if math.sin(th) - b >= 0 else 0
        sf = 1 if g == 1 else (0 if g == -1 else s_law)
        # samples until the phase leaves the ON arc / reaches its start (tick._on_arc_coordinate)
        phi = th - (HALF_PI - PI * d)
        if phi < 0:
            phi = phi + TWO_PI
        elif phi >= TWO_PI:
            phi = phi - TWO_PI
        if g != 0:
            js = m + 1
        else:
            if sf == 1:
                x = (TWO_PI * d - phi) / inc
                jf = math.floor(x) + 1.0
            else:
                x = (TWO_PI - phi) / inc
                jf = math.ceil(x)
            if jf < 1.0:
                jf = 1.0
            if jf > m + 1.0:
                jf = m + 1.0
            js = int(jf)
            if js <= m:  # confirm against the sample-wise definition
                before = 1 if math.sin(th + (js - 1) * inc) - b >= 0 else 0
                at = 1 if math.sin(th + js * inc) - b >= 0 else 0
                if before != sf:
                    js = js - 1
                elif at == sf:
                    js = js + 1
        prev = s[i]
        if lockout:
            need = on_min if prev == 1 else off_min
            j_free = need - held[i]
            if j_free < 0:
                j_free = 0
            if sf != prev:
                jsw = j_free if j_free < js else m + 1
                blocked = j_free > 0 or js < m
            else:
                jsw = js if js > j_free else j_free
                blocked = js < m and j_free > js
            if blocked:
                lockouts[i] += 1
            s_start = prev
            h_new = held[i] + m
        else:
            jsw = js if js < m else m + 1
            s_start = sf
            h_new = m if sf != prev else held[i] + m
        if s_start == 1:
            base_p += P[i]
        T[i], s_end = _temperature(Ti, s_start, jsw, m, Teq_on[i], Ta[i], log_decay[i], decay_m[i])
        if s_end != s_start:
            dp[jsw] += P[i] * (s_end - s_start)
            h_new = m - jsw
        s[i] = s_end
        held[i] = h_new
        # phase advance (tick._advance_phase: exact either way)
        xth = th0 + m * inc
        if xth >= TWO_PI:
            xth = xth % TWO_PI
        theta[i] = xth
    acc = base_p
    for j in range(m):
        acc += dp[j]
        power[j] = acc


def _hysteresis_tick_kernel(T, s, held, Tmin, Tmax, Teq_on, Ta, P, log_decay, decay_m, m, power):
    """One event tick of the thermostat (eq. (1)) for every TCL, in place (tick.hysteresis_tick_events)."""
    n = T.size
    base_p = 0.0
    dp = np.zeros(m + 1)
    for i in range(n):
        Ti = T[i]
        prev = s[i]
        sf = 1 if Ti > Tmax[i] else (0 if Ti < Tmin[i] else prev)
        Teq = Teq_on[i] if sf == 1 else Ta[i]
        thr = Tmin[i] if sf == 1 else Tmax[i]
        x = (thr - Teq) / (Ti - Teq)
        js = m + 1
        if x > 0:   # else the threshold is never reached with the switch held (reference: inf)
            jc = math.floor(math.log(x) / log_decay[i]) + 1.0
            if math.isfinite(jc):
                if jc < 1.0:
                    jc = 1.0
                if jc < m:
                    js = int(jc)
        if sf == 1:
            base_p += P[i]
        T[i], s_end = _temperature(Ti, sf, js, m, Teq_on[i], Ta[i], log_decay[i], decay_m[i])
        if s_end != sf:
            dp[js] += P[i] * (s_end - sf)
            held[i] = m - js
        else:
            held[i] = m if sf != prev else held[i] + m
        s[i] = s_end
    acc = base_p
    for j in range(m):
        acc += dp[j]
        power[j] = acc


class EventKernels:
    """The compiled event ticks bound to one fleet: call :meth:`da` / :meth:`hysteresis` per tick.

    Holds the per-TCL constants the kernels read (contiguous float64) and the duty channel's
    ``s0`` (recomputed, with numpy's ``duty_bias`` as the reference does, whenever ``st.duty`` is a
    new array — :func:`edge_agent.law.set_duty` always assigns one; a write into ``st.duty`` in
    place would not be seen), so a tick is one compiled call. Same signature and result as
    :func:`edge_agent.law.da_tick_events` / :func:`edge_agent.law.hysteresis_tick_events`."""

    def __init__(self, p: TCLParams, cfg: LawConfig, k: NDArray, log_decay: NDArray, decay_m: NDArray) -> None:
        self.p, self.cfg = p, cfg
        self.k = np.ascontiguousarray(k, dtype=np.float64)
        self.log_decay = np.ascontiguousarray(log_decay, dtype=np.float64)
        self.decay_m = np.ascontiguousarray(decay_m, dtype=np.float64)
        self.m = cfg.samples_per_tick
        self.power = np.empty(self.m)
        k = load()
        self._da, self._hyst = k["da"], k["hysteresis"]
        self._duty_src: NDArray | None = None
        self._s0 = p.s0
        self._no_clock = np.zeros(1)

    def _duty(self, st: TCLState) -> tuple[NDArray, NDArray, bool]:
        if st.duty is None:
            return self.p.d, self.p.s0, False
        if st.duty is not self._duty_src:     # set_duty replaces the array: recompute s0 once
            self._duty_src, self._s0 = st.duty, duty_bias(st.duty)
        return st.duty, self._s0, True

    def da(self, st: TCLState, t: float, alpha: float, cfg: LawConfig | None = None,
           out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """One DA tick; returns P_agg at its ``m`` samples, kW (into ``out`` if given, else a new array)."""
        cfg = cfg or self.cfg
        p = self.p
        duty, s0, use_arc = self._duty(st)
        on_min, off_min = cfg.lockout_samples()
        clock = phase_clock(st, st.f if cfg.cycle_factor == 1.0 else st.f * cfg.cycle_factor, t, cfg)
        _prepare(st)
        self._da(st.T, st.s, st.theta, st.f, st.guard, st.overrides, st.held, st.lockouts,
                        np.ascontiguousarray(duty, dtype=np.float64), s0, st.arc, use_arc, self.k,
                        p.Tmin, p.Tmax, p.Teq_on, p.Ta, p.P, self.log_decay, self.decay_m, float(t), float(alpha),
                        self.m, float(cfg.dt), bool(cfg.guard), float(cfg.guard_margin), cfg.phase_mode == "absolute",
                        float(cfg.lock_gain), float(cfg.max_rate_dev), float(cfg.cycle_factor), bool(cfg.lockout),
                        on_min, off_min, st.clock if clock is not None else self._no_clock, clock is not None,
                        float(cfg.h), self.power if out is None else out)
        return self.power.copy() if out is None else out

    def hysteresis(self, st: TCLState, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """One thermostat tick; returns P_agg at its ``m`` samples, kW (into ``out`` if given)."""
        p = self.p
        _prepare(st)
        self._hyst(st.T, st.s, st.held, p.Tmin, p.Tmax, p.Teq_on, p.Ta, p.P, self.log_decay,
                                self.decay_m, self.m, self.power if out is None else out)
        return self.power.copy() if out is None else out


def _prepare(st: TCLState) -> None:
    """The kernels write the state in place: make sure each array is its own, contiguous, of the
    dtype they expect (the numpy engine rebinds arrays instead, so views may be shared)."""
    for name, dtype in (("T", np.float64), ("theta", np.float64), ("f", np.float64), ("arc", np.float64),
                        ("s", np.int8), ("guard", np.int8), ("overrides", np.int64), ("held", np.int64),
                        ("lockouts", np.int64), ("clock", np.float64)):
        a = getattr(st, name)
        if a is None:
            continue
        if a.dtype != dtype or not a.flags.c_contiguous or not a.flags.writeable or a.base is not None:
            setattr(st, name, np.array(a, dtype=dtype))
