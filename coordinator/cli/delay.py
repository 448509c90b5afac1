"""``tclfleet delay``: the delay calculator, α ↔ P_norm for a fleet (exact, steady state of eq. 11)."""

from __future__ import annotations

import argparse

from tclbase.cliutil import emit, json_arg
from tclbase.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("delay", help="delay calculator: α ↔ P_norm for a fleet (exact, steady state of eq. 11)",
                       description="Exact steady-state P_norm(α) = (P_rms(0) - P_rms(α)) / P_rms(0) x 100 of a "
                                   "frequency-locked fleet, and its inverse on [0, 2π/N]. The fleet is homogeneous "
                                   "(--d, --power) or drawn uniformly from --d-range/--power-range with --seed.")
    p.add_argument("--n", type=int, required=True, help="number of TCLs")
    p.add_argument("--d", type=float, default=0.5083, help="duty cycle (default 0.5083, Table II)")
    p.add_argument("--d-range", type=float, nargs=2, metavar=("LO", "HI"), help="draw duty cycles from [LO, HI]")
    p.add_argument("--power", type=float, default=1.66, help="power per TCL, kW (default 1.66)")
    p.add_argument("--power-range", type=float, nargs=2, metavar=("LO", "HI"), help="draw powers from [LO, HI] kW")
    p.add_argument("--random-slots", action="store_true", help="random slot permutation (default k = 0..N-1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--p-norm", type=float, action="append", help="requested P_norm, %% -> α (repeatable)")
    p.add_argument("--alpha", type=float, action="append", help="α, rad -> P_norm (repeatable)")
    p.add_argument("--clip", action="store_true", help="clip unreachable P_norm requests instead of failing")
    json_arg(p)
    p.set_defaults(func=_delay)


def _delay(args: argparse.Namespace) -> int:
    import math

    import numpy as np

    from coordinator.delay_calculator import DelayCalculator, Unreachable, peak_power

    if args.n < 1:
        raise UsageError("--n must be >= 1")
    rng = np.random.default_rng(args.seed)
    d = rng.uniform(*args.d_range, args.n) if args.d_range else np.full(args.n, args.d)
    P = rng.uniform(*args.power_range, args.n) if args.power_range else np.full(args.n, args.power)
    k = rng.permutation(args.n) if args.random_slots else None
    try:
        calc = DelayCalculator(P, d, k=k)
    except ValueError as e:
        raise UsageError(str(e)) from None
    lo, hi = calc.reachable()
    rms_max = float(calc.rms(calc.alpha_max)[0])
    monotone = bool(calc.monotone())
    doc: dict = {"n": calc.n, "mean_power_kW": float(calc.mean_power), "rms0_kW": float(calc.rms0),
                 "rms_alpha_max_kW": rms_max, "alpha_max_rad": float(calc.alpha_max),
                 "reachable_p_norm_pct": [float(lo), float(hi)], "monotone": monotone, "alpha": [], "p_norm": []}
    lines = [f"N = {calc.n}, sum(P d) = {calc.mean_power:.4f} kW (mean, any α), P_rms(0) = {calc.rms0:.4f} kW, "
             f"P_rms(2π/N) = {rms_max:.4f} kW",
             f"reachable P_norm on α ∈ [0, 2π/N = {calc.alpha_max:.6g} rad]: [{lo:.4f}, {hi:.4f}] %, "
             f"monotone on the scan grid: {monotone}"]
    for a in args.alpha or []:
        if not math.isfinite(a):
            raise UsageError("--alpha must be finite")
        lo_p, hi_p = (float(v[0]) for v in peak_power(calc.P, calc.d, calc.k, a))
        pn, rms = float(calc.p_norm(a)[0]), float(calc.rms(a)[0])
        doc["alpha"].append({"alpha_rad": a, "x": a * calc.n / (2 * math.pi), "p_norm_pct": pn, "rms_kW": rms,
                             "p_agg_kW": [lo_p, hi_p]})
        lines.append(f"alpha {a:.6e} rad (x = αN/2π = {a * calc.n / (2 * math.pi):.4f}) -> P_norm {pn:.4f} %, "
                     f"P_rms {rms:.4f} kW, P_agg in [{lo_p:.3f}, {hi_p:.3f}] kW")
    for t in args.p_norm or []:
        try:
            a = calc.alpha_for(t, clip=args.clip)
        except Unreachable as e:
            raise UsageError(str(e)) from None
        except ValueError as e:
            raise UsageError(str(e)) from None
        got = float(calc.p_norm(a)[0])
        doc["p_norm"].append({"p_norm_pct": t, "alpha_rad": float(a), "alpha_deg": math.degrees(a),
                              "x": a * calc.n / (2 * math.pi), "achieved_pct": got})
        lines.append(f"P_norm {t:.4f} % -> alpha = {a:.9e} rad = {math.degrees(a):.6f} deg "
                     f"(x = {a * calc.n / (2 * math.pi):.5f}), achieved {got:.6f} %")
    emit(args, doc, "\n".join(lines))
    return 0
