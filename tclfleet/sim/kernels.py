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

Both cores: a tick runs the fleet in blocks of :data:`BLOCK` TCLs, each block summing its own
P_agg (its power at the tick start, its steps at the switches), the blocks then added in order
(:func:`_combine_py`). The block size does not depend on the thread count, so neither does one
bit of P_agg: :data:`threads` threads (``TCLFLEET_THREADS``, default every core this process may
run on, :func:`threads_setting`) take runs of blocks in turn, on a persistent pool, the kernels
releasing the GIL (``nogil``); a fleet of one block runs in the calling thread
(:mod:`tclfleet.sim.kernel_run` binds the kernels to a fleet and runs them).

Half of a TCL's tick was its ``sin`` and a fifth its ``fmod``: :func:`_on_arc_py` decides the
switch from the ON arc's edges wherever the sine's sign is certain, :func:`_mod_2pi_py` takes the
remainder with one fused multiply-add wherever that is exact — the same bits either way (tests
compare each with its plain form) — and the constants are read as rows of one array.
"""

from __future__ import annotations

import importlib.util
import math
import os

import numpy as np
from numpy.typing import NDArray

_FORCE = os.environ.get("TCLFLEET_NUMBA", "").strip()
if _FORCE not in ("", "0", "1"):   # an unknown value is an error, not silently "auto" (tclfleet.cli checks it first)
    raise ValueError(f"environment variable TCLFLEET_NUMBA={_FORCE!r}: unknown value; use one of 0, 1 "
                     f"(0 forbids the compiled simulator kernels, 1 forces them), or leave it unset")
#: numba is installed and not forbidden (``TCLFLEET_NUMBA=0``); found without importing it
AVAILABLE = _FORCE != "0" and importlib.util.find_spec("numba") is not None
#: a run of at least this many TCL-ticks (N × control ticks) pays for loading the kernels
MIN_TCL_TICKS = 10_000_000
#: TCLs per block of a tick (the unit of work of a thread; fixed, so P_agg is the same bits whatever the threads)
BLOCK = 4096
_compiled: dict[str, object] = {}


def threads_setting(value: str | int | None = None, source: str = "environment variable TCLFLEET_THREADS") -> int:
    """The number of threads the kernels run a tick on — the one rule: ``value`` (an integer >= 1 or
    its digits), else ``TCLFLEET_THREADS`` (empty: unset), else every core this process may run on
    (its CPU affinity). A bad value is a :class:`ValueError` naming ``source``."""
    if value is None:
        value = os.environ.get("TCLFLEET_THREADS", "").strip()
        if not value:
            return _cores()
    text = str(value).strip()
    if isinstance(value, bool) or not (text.isascii() and text.isdigit()) or int(text) < 1:
        shown = f"{source}={value!r}" if source else repr(value)
        raise ValueError(f"{shown}: the number of simulator threads must be an integer >= 1 "
                         f"(unset: every core this process may run on, {_cores()} here)")
    return int(text)


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


#: the threads a tick runs on (:func:`threads_setting`; :func:`set_threads` changes it)
threads = threads_setting()


def set_threads(n: int | str | None, source: str = "--threads") -> int:
    """Set :data:`threads` (``None``: back to the environment / every core; a bad value: a
    :class:`ValueError` naming ``source``); returns it. Kernels bound before keep theirs."""
    global threads
    threads = threads_setting(n, source) if n is not None else threads_setting()
    return threads


def worth_it(n_tcl_ticks: int) -> bool:
    """Whether a run of ``n_tcl_ticks`` should use the compiled kernels (see the module docstring)."""
    if not AVAILABLE:
        return False
    return bool(_compiled) or _FORCE == "1" or n_tcl_ticks >= MIN_TCL_TICKS


def load() -> dict[str, object]:
    """The compiled kernels by name (numba is imported, and they are compiled or loaded from its
    cache, on the first call)."""
    global _temperature, _combine, _on_arc, _mod_2pi, _fma
    if not _compiled:
        from numba import njit

        # the kernels call the compiled helpers: numba resolves the module globals when it compiles them
        _temperature = njit(cache=True, nogil=True)(_temperature_py)
        _combine = njit(cache=True, nogil=True)(_combine_py)
        _on_arc = njit(cache=True, nogil=True)(_on_arc_py)
        _fma = _fma_intrinsic()
        _mod_2pi = njit(cache=True, nogil=True)(_mod_2pi_py)
        _compiled["combine"] = _combine
        for name, fn in (("da", _da_tick_kernel), ("hysteresis", _hysteresis_tick_kernel)):
            _compiled[name] = njit(cache=True, nogil=True)(fn)
    return _compiled


TWO_PI = 2.0 * np.pi
INV_TWO_PI = 1.0 / TWO_PI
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


# the columns of a fleet's constants ``C`` (n, 8) and of its duty channel ``D`` (n, 4), a row per
# TCL: one stream of memory each (at N = 10⁶ the kernels wait on memory: twelve arrays cost 16 % more)
_K, _TMIN, _TMAX, _TEQ, _TA, _P, _LD, _DM = range(8)
_DUTY, _S0, _LO, _HI = range(4)

#: |s0| beyond which the arc's edges are not used (the sine is then flat at them): always the sine
EDGE_S0_MAX = 0.999
#: a phase this far (rad) from both edges of the ON arc is ON or OFF whatever the last bits of a sine
ARC_EDGE = 1e-6


def arc_edges(s0: NDArray) -> tuple[NDArray, NDArray]:
    """The edges of each ON arc ``sin θ ≥ s0``: ``asin s0`` and ``π − asin s0`` (NaN where
    ``|s0| > EDGE_S0_MAX``: the kernels then take the sine)."""
    s0 = np.asarray(s0, dtype=np.float64)
    lo = np.arcsin(np.clip(s0, -1.0, 1.0))
    lo[~(np.abs(s0) <= EDGE_S0_MAX)] = np.nan
    return lo, np.pi - lo


def _on_arc_py(th, b, lo, hi, edge):
    """``1 if sin th − b >= 0 else 0`` — the law's switch — without the sine when ``th`` (in
    [0, 2π)) is further than ``edge`` from both roots ``lo``, ``hi`` of ``sin θ = b`` (its
    :func:`arc_edges`; ``v``: the signed distance to the nearer, > 0 on the ON arc). There
    ``|sin th − b| ≥ edge · √(1 − b²)/2 > 2e-8`` (``|b| ≤ 0.999``), or the signs of ``sin th`` and
    ``b`` differ, while the computed sine is within 1e-15 of the true one and of its sign: the
    switch is the one the sine gives (any faithful sine's, numpy's included). The sine was half
    the cost of a TCL's tick."""
    v = min(th - lo, hi - th) if lo >= 0.0 else max(hi - th, th - (lo + TWO_PI))
    if th >= 0.0 and th < TWO_PI and abs(v) >= edge:   # NaN edges: v is NaN
        return 1 if v > 0.0 else 0
    return 1 if math.sin(th) - b >= 0 else 0


def _mod_2pi_py(x):
    """``x % TWO_PI``, the same bits (Python's modulo, numba's ``fmod`` and sign fix), without
    ``fmod`` for 0 ≤ x < 1e6: ``x − q·2π`` with ``q = ⌊x · (1/2π)⌋`` is the exact remainder when
    ``q`` is the true quotient, so one fused multiply-add (one rounding of an exact, representable value)
    gives it; a ``q`` off by one puts the result outside [0, 2π), where ``fmod`` decides."""
    if x >= 0.0 and x < 1e6:
        r = _fma(-math.floor(x * INV_TWO_PI), TWO_PI, x)
        if r >= 0.0 and r < TWO_PI:
            return r
    return x % TWO_PI


def _fma_intrinsic():
    """``fma(a, b, c)`` = a·b + c rounded once (llvm.fma), for the compiled kernels."""
    from numba.core import types
    from numba.extending import intrinsic

    @intrinsic
    def fma(typingctx, a, b, c):
        def codegen(context, builder, signature, args):
            return builder.fma(*args)
        return types.float64(types.float64, types.float64, types.float64), codegen
    return fma


_on_arc = _on_arc_py             # replaced by their compiled forms in load()
_mod_2pi = _fma = None


def _combine_py(base_out, dp_out, m, power):
    """P_agg of a tick from its blocks' sums, in block order: the power at the tick start, then the
    steps of each sample (one block: exactly the sum of a single pass over the fleet)."""
    nb = base_out.size
    acc = 0.0
    for blk in range(nb):
        acc += base_out[blk]
    for j in range(m):
        step = 0.0
        for blk in range(nb):
            step += dp_out[blk, j]
        acc += step
        power[j] = acc


_combine = _combine_py           # replaced by its compiled form in load()


def _da_tick_kernel(b0, b1, block, base_out, dp_out, finish, T, s, theta, f, guard, overrides, held, lockouts,
                    D, arc, use_arc, C, t, alpha, m, dt, guard_on, margin, absolute, gain, max_dev, cycle_factor,
                    lockout, on_min, off_min, clock, use_clock, h, edge, power):
    """One DA tick (eq. (11), (1)) for the TCLs of blocks ``b0 .. b1 - 1`` (``block`` TCLs each), in
    place: a block's power at the tick start goes to ``base_out[blk]``, its steps at the switches to
    ``dp_out[blk]``; with ``finish``, ``power`` (m,) then receives P_agg, kW (:func:`_combine_py`).

    Line for line the arithmetic of ``_tick_start``, ``da_tick_events``, ``_switch_once`` and
    ``_locked_out_events`` in :mod:`edge_agent.law.tick` (see those for the why)."""
    n = T.size
    for blk in range(b0, b1):
        base_p = 0.0
        dp = dp_out[blk]
        dp[:] = 0.0
        for i in range(blk * block, min(n, (blk + 1) * block)):
            Ti = T[i]
            # comfort guard at the tick boundary (comfort.guard_update)
            g = 0
            if guard_on:
                g = guard[i]
                if g == 1 and Ti <= C[i, _TMAX]:
                    g = 0
                if g == -1 and Ti >= C[i, _TMIN]:
                    g = 0
                hot = Ti > C[i, _TMAX] + margin
                cold = Ti < C[i, _TMIN] - margin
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
                    xc = _mod_2pi(xc)
                clock[i] = xc
            if absolute:
                target = ref + alpha * C[i, _K]
                th0 = _mod_2pi(target)
                omega = TWO_PI * fr
            else:
                base = TWO_PI * fr
                err = _mod_2pi(ref + alpha * C[i, _K] - th0 + PI) - PI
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
            d = D[i, _DUTY]
            b = D[i, _S0]
            th = th0
            if use_arc:
                th = th0 - arc[i]
                if th < 0.0:
                    th = th + TWO_PI
            lo, hi = D[i, _LO], D[i, _HI]
            s_law = _on_arc(th, b, lo, hi, edge)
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
                # (selects, not branches: ON/OFF is a coin toss per TCL, a mispredicted branch each)
                x = ((TWO_PI * d - phi) if sf == 1 else (TWO_PI - phi)) / inc
                fx = math.floor(x)
                cx = math.ceil(x)
                jf = (fx + 1.0) if sf == 1 else cx
                if jf < 1.0:
                    jf = 1.0
                if jf > m + 1.0:
                    jf = m + 1.0
                js = int(jf)
                if js <= m:  # confirm against the sample-wise definition
                    before = _on_arc(th + (js - 1) * inc, b, lo, hi, edge)
                    at = _on_arc(th + js * inc, b, lo, hi, edge)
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
            base_p += C[i, _P] if s_start == 1 else 0.0
            T[i], s_end = _temperature(Ti, s_start, jsw, m, C[i, _TEQ], C[i, _TA], C[i, _LD], C[i, _DM])
            if s_end != s_start:
                dp[jsw] += C[i, _P] * (s_end - s_start)
                h_new = m - jsw
            s[i] = s_end
            held[i] = h_new
            # phase advance (tick._advance_phase: exact either way)
            xth = th0 + m * inc
            if xth >= TWO_PI:
                xth = _mod_2pi(xth)
            theta[i] = xth
        base_out[blk] = base_p
    if finish:
        _combine(base_out, dp_out, m, power)


def _hysteresis_tick_kernel(b0, b1, block, base_out, dp_out, finish, T, s, held, C, m, power):
    """One event tick of the thermostat (eq. (1)) for the TCLs of blocks ``b0 .. b1 - 1``, in place
    (tick.hysteresis_tick_events; the blocks as in :func:`_da_tick_kernel`)."""
    n = T.size
    for blk in range(b0, b1):
        base_p = 0.0
        dp = dp_out[blk]
        dp[:] = 0.0
        for i in range(blk * block, min(n, (blk + 1) * block)):
            Ti = T[i]
            prev = s[i]
            sf = 1 if Ti > C[i, _TMAX] else (0 if Ti < C[i, _TMIN] else prev)
            Teq = C[i, _TEQ] if sf == 1 else C[i, _TA]
            thr = C[i, _TMIN] if sf == 1 else C[i, _TMAX]
            x = (thr - Teq) / (Ti - Teq)
            js = m + 1
            if x > 0:   # else the threshold is never reached with the switch held (reference: inf)
                jc = math.floor(math.log(x) / C[i, _LD]) + 1.0
                if math.isfinite(jc):
                    if jc < 1.0:
                        jc = 1.0
                    if jc < m:
                        js = int(jc)
            if sf == 1:
                base_p += C[i, _P]
            T[i], s_end = _temperature(Ti, sf, js, m, C[i, _TEQ], C[i, _TA], C[i, _LD], C[i, _DM])
            if s_end != sf:
                dp[js] += C[i, _P] * (s_end - sf)
                held[i] = m - js
            else:
                held[i] = m if sf != prev else held[i] + m
            s[i] = s_end
        base_out[blk] = base_p
    if finish:
        _combine(base_out, dp_out, m, power)
