"""The compiled kernels of :mod:`tclfleet.sim.kernels` bound to one fleet and run over its blocks.

A tick of :class:`EventKernels` is one compiled call per thread: the caller runs the first run of
blocks, the persistent pool (:func:`run_pool`) the others, then the blocks' sums are added in
block order. What else the simulator does to every TCL each tick runs the same way, bit for bit
what its numpy form gives (``tests/test_sim_kernels.py`` checks each): the comfort tally
(:meth:`EventKernels.comfort`, ``ComfortAccumulator.add``), the complete graph's consensus step
(:meth:`EventKernels.consensus`, ``complete_graph_step``) and the order parameter of a recorded
row (:meth:`EventKernels.order_parameter`). Profiled at N = 10⁶ (DA, h = 10 s), their numpy forms
took 10 ms a tick beside the kernel's 46 ms on one thread.
"""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray

from edge_agent.law import ComfortAccumulator, LawConfig, TCLParams, TCLState
from edge_agent.law.switching import duty_bias
from edge_agent.law.tick import phase_clock

from . import kernels as K

_pool = None
_pool_pid = 0
#: runs of blocks per thread a tick is cut into, at most, and the fewest blocks in a run
PIECES, PIECE_BLOCKS = 4, 16


def run_pool(n_workers: int):
    """The persistent pool of (at least) ``n_workers`` threads that run blocks beside the caller —
    this process's: a forked child (``tclfleet regulate``'s counterfactual) makes its own, the
    parent's threads not being there."""
    global _pool, _pool_pid
    if _pool is None or _pool._max_workers < n_workers or _pool_pid != os.getpid():
        from concurrent.futures import ThreadPoolExecutor

        old = _pool if _pool_pid == os.getpid() else None
        _pool, _pool_pid = ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="tclfleet-kernel"), os.getpid()
        if old is not None:
            old.shutdown(wait=False)
    return _pool


def _comfort_py(b0, b1, block, T, Tmin, Tmax, h, h_min, time_outside, degree_minutes, worst):
    """``ComfortAccumulator.add`` for the TCLs of blocks ``b0 .. b1 - 1``, the same bits: ``excursion``
    (numpy's ``maximum``: the first operand unless the second is larger or it is NaN), then the
    tallies — untouched inside the band, where numpy adds +0.0 to sums that are never −0.0 and takes
    the maximum of a worst ≥ 0 and 0 (three arrays less to read and write for most TCLs).

    The body is written out here, not called: a compiled helper taking the three tally arrays cost
    ~30 ns a TCL (the arrays passed, and reference-counted, on every call), 4x this whole loop."""
    for i in range(b0 * block, min(T.size, b1 * block)):
        Ti = T[i]
        a = Ti - Tmax[i]
        if not (a >= 0.0 or a != a):
            a = 0.0
        c = Tmin[i] - Ti
        if not (c >= 0.0 or c != c):
            c = 0.0
        e = a + c
        if e != 0.0:        # outside the band, or NaN
            time_outside[i] += h if e > 0 else 0.0
            degree_minutes[i] += e * h_min
            w = worst[i]
            worst[i] = w if (w >= e or w != w) else e


def _consensus_py(b0, b1, block, f, mean, c, out):
    """``complete_graph_step``'s ``mean + (f − mean) c`` for the TCLs of blocks ``b0 .. b1 - 1``."""
    for i in range(b0 * block, min(f.size, b1 * block)):
        out[i] = mean + (f[i] - mean) * c


def load() -> dict[str, object]:
    """:func:`kernels.load`'s kernels and this module's, compiled (or loaded from numba's cache)."""
    k = K.load()
    if "comfort" not in k:
        from numba import njit

        k["comfort"] = njit(cache=True, nogil=True)(_comfort_py)
        k["consensus"] = njit(cache=True, nogil=True)(_consensus_py)
    return k


class EventKernels:
    """The compiled event ticks bound to one fleet: call :meth:`da` / :meth:`hysteresis` per tick.

    Holds what the kernels read of each TCL as rows — the constants ``C`` (slot, deadband, ON
    equilibrium, ambient, power, decays) and the duty channel ``D`` (duty, ``s0`` with numpy's
    ``duty_bias`` as the reference computes it, the ON arc's edges) — refreshed when the fleet or
    the state *rebinds* an array (:func:`edge_agent.law.set_duty`, ``set_ambient`` and the set-point
    controller do; a write into one in place would not be seen). Same signature and result as
    :func:`edge_agent.law.da_tick_events` / :func:`edge_agent.law.hysteresis_tick_events`.
    ``threads`` (default :data:`kernels.threads`) and ``block`` (:data:`kernels.BLOCK`) are fixed here."""

    def __init__(self, p: TCLParams, cfg: LawConfig, k: NDArray, log_decay: NDArray, decay_m: NDArray,
                 threads: int | None = None, block: int | None = None) -> None:
        self.p, self.cfg = p, cfg
        self.m = cfg.samples_per_tick
        self.power = np.empty(self.m)
        self._k = load()
        # the per-TCL constants, a row per TCL (kernels._K ...): the slots and decays fixed, the
        # columns from p refreshed when p rebinds an array (the weather, a set-point controller)
        self.C = np.empty((p.n, 8))
        self.C[:, K._K], self.C[:, K._LD], self.C[:, K._DM] = k, log_decay, decay_m
        self._c_src: list[object] = [None] * 8
        self.D = np.empty((p.n, 4))          # the duty channel: duty, s0 and the ON arc's edges
        self._d_src: tuple = ()
        self.edge = K.ARC_EDGE
        self._no_clock = np.zeros(1)
        self.block = int(block or K.BLOCK)
        nb = -(-p.n // self.block) or 1
        self.base_out, self.dp_out = np.zeros(nb), np.zeros((nb, self.m + 1))
        nt = min(K.threads_setting(threads, "threads") if threads is not None else K.threads, nb)
        self._nt = nt
        #: the runs of blocks [b0, b1) the threads take in turn, up to PIECES a thread but no run
        #: under PIECE_BLOCKS blocks (a call costs ~20 µs of the GIL): a thread another process
        #: slows is left fewer (which thread sums a block does not change its bits)
        npieces = max(nt, min(PIECES * nt, nb // PIECE_BLOCKS))
        self.chunks = [(nb * j // npieces, nb * (j + 1) // npieces) for j in range(npieces)]
        self._pool = run_pool(nt - 1) if nt > 1 else None
        self._f_bufs: list[NDArray] = []
        self._z: NDArray | None = None

    @property
    def n_threads(self) -> int:
        return self._nt

    def _blocks(self, fn, *args) -> None:
        """``fn(b0, b1, *args)`` over every block: the caller and the pool's threads take the runs
        of blocks in turn (``next`` on a list iterator is atomic under the GIL); all done on return."""
        if self._pool is None:
            fn(0, len(self.base_out), *args)
            return
        runs = iter(self.chunks)

        def work():
            for b0, b1 in runs:
                fn(b0, b1, *args)
        futs = [self._pool.submit(work) for _ in range(self._nt - 1)]
        work()
        for fu in futs:
            fu.result()

    def _tick(self, kernel, args: tuple, out: NDArray | None) -> NDArray[np.float64]:
        power = self.power if out is None else out
        head = (self.block, self.base_out, self.dp_out)
        if self._pool is None:
            kernel(0, len(self.base_out), *head, True, *args, power)
        else:
            self._blocks(kernel, *head, False, *args, power)
            self._k["combine"](self.base_out, self.dp_out, self.m, power)
        return power.copy() if out is None else out

    def _consts(self) -> NDArray[np.float64]:
        p = self.p
        for j, name in ((K._TMIN, "Tmin"), (K._TMAX, "Tmax"), (K._TEQ, "Teq_on"), (K._TA, "Ta"), (K._P, "P")):
            a = getattr(p, name)
            if a is not self._c_src[j]:
                self.C[:, j], self._c_src[j] = a, a
        return self.C

    def _duty(self, st: TCLState) -> tuple[NDArray, bool]:
        key = (self.p.d, self.p.s0) if st.duty is None else (st.duty,)
        if len(key) != len(self._d_src) or any(a is not b for a, b in zip(key, self._d_src)):
            # set_duty (and the weather) replace the arrays: s0, with numpy's duty_bias as the
            # reference computes it, and the edges once per new duty
            duty, s0 = (self.p.d, self.p.s0) if st.duty is None else (st.duty, duty_bias(st.duty))
            self.D[:, K._DUTY], self.D[:, K._S0] = duty, s0
            self.D[:, K._LO], self.D[:, K._HI] = K.arc_edges(s0)
            self._d_src = key
        return self.D, st.duty is not None

    def da(self, st: TCLState, t: float, alpha: float, cfg: LawConfig | None = None,
           out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """One DA tick; returns P_agg at its ``m`` samples, kW (into ``out`` if given, else a new array)."""
        cfg = cfg or self.cfg
        D, use_arc = self._duty(st)
        on_min, off_min = cfg.lockout_samples()
        # the scaled frequencies only when phase_clock reads them (the first integrated tick)
        scaled = cfg.cycle_factor != 1.0 and cfg.phase_clock == "integrated" and st.clock is None
        clock = phase_clock(st, st.f * cfg.cycle_factor if scaled else st.f, t, cfg)
        _prepare(st)
        return self._tick(self._k["da"], (
            st.T, st.s, st.theta, st.f, st.guard, st.overrides, st.held, st.lockouts, D, st.arc, use_arc,
            self._consts(), float(t), float(alpha), self.m, float(cfg.dt), bool(cfg.guard), float(cfg.guard_margin),
            cfg.phase_mode == "absolute", float(cfg.lock_gain), float(cfg.max_rate_dev), float(cfg.cycle_factor),
            bool(cfg.lockout), on_min, off_min, st.clock if clock is not None else self._no_clock, clock is not None,
            float(cfg.h), float(self.edge)), out)

    def hysteresis(self, st: TCLState, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """One thermostat tick; returns P_agg at its ``m`` samples, kW (into ``out`` if given)."""
        _prepare(st)
        return self._tick(self._k["hysteresis"], (st.T, st.s, st.held, self._consts(), self.m), out)

    def comfort(self, acc: ComfortAccumulator, T: NDArray, Tmin: NDArray, Tmax: NDArray, h: float) -> None:
        """``acc.add(T, Tmin, Tmax, h)``, the same bits, over the blocks."""
        arrs = [np.ascontiguousarray(a, dtype=np.float64) for a in (T, Tmin, Tmax)]
        if not all(x.flags.c_contiguous and x.dtype == np.float64 and x.flags.writeable
                   for x in (acc.time_outside, acc.degree_minutes, acc.worst)):
            acc.add(T, Tmin, Tmax, h)
            return
        self._blocks(self._k["comfort"], self.block, *arrs, float(h), float(h) / 60.0,
                     acc.time_outside, acc.degree_minutes, acc.worst)
        acc.duration += h

    def _consensus_out(self, f: NDArray, W: float, h: float) -> tuple[NDArray, float, float]:
        """``complete_graph_step``'s mean and factor, and the array for its result: one of two this
        object owns, in turn (the frequencies of two steps ago are overwritten)."""
        mean = f.mean()
        c = np.exp(-W * f.size * h)
        if not self._f_bufs:
            self._f_bufs = [np.empty(f.size), np.empty(f.size)]
        return self._f_bufs[0] if f is not self._f_bufs[0] else self._f_bufs[1], float(mean), float(c)

    def consensus(self, f: NDArray, W: float, h: float) -> NDArray[np.float64]:
        """``complete_graph_step(f, W, h)``, the same bits, over the blocks (a new array, see
        :meth:`_consensus_out`)."""
        f = np.ascontiguousarray(f, dtype=float)
        out, mean, c = self._consensus_out(f, W, h)
        self._blocks(self._k["consensus"], self.block, f, mean, c, out)
        return out

    def order_parameter(self, theta: NDArray) -> float:
        """``switching.order_parameter(theta)``, the same bits: ``exp(iθ)`` over the blocks (numpy,
        which releases the GIL), then numpy's mean of the whole."""
        th = np.asarray(theta, dtype=float)
        if self._z is None or self._z.size != th.size:
            self._z = np.empty(th.size, dtype=complex)
        z, b = self._z, self.block

        def part(b0, b1):
            sl = slice(b0 * b, min(th.size, b1 * b))
            np.exp(np.multiply(1j, th[sl], out=z[sl]), out=z[sl])
        self._blocks(part)
        return float(np.abs(np.mean(z)))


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
