"""``tclfleet loadfollow``: offline load following over the population simulator (Section V-B)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclbase.cliutil import deprecated_alias, emit, json_arg
from tclbase.errors import UsageError


def parse_reference(spec: str, p_base: float | None, amplitude: float | None, calc=None, time_scale: float = 1.0):
    """A reference from ``constant:V``, ``steps:t:p,t:p,...``, ``csv:FILE`` or ``pjm[:DAY]``."""
    from coordinator import reference as R

    kind, _, rest = spec.partition(":")
    try:
        if kind == "constant":
            return R.Constant(float(rest))
        if kind == "steps":
            return R.Steps.parse(rest)
        if kind == "csv":
            return R.CsvReference(Path(rest))
        if kind == "pjm":
            day: str | int = rest if rest and not rest.isdigit() else int(rest or 0)
            if calc is not None and (p_base is None or amplitude is None):
                lo, hi = float(calc.rms(calc.alpha_max)[0]), calc.rms0
                p_base = 0.5 * (lo + hi) if p_base is None else p_base
                amplitude = 0.4 * (hi - lo) if amplitude is None else amplitude
            if p_base is None or amplitude is None:
                raise ValueError("pjm needs --p-base and --amplitude")
            return R.PJMRegulation(p_base=p_base, amplitude=amplitude, day=day, time_scale=time_scale)
    except R.ReferenceFileError as e:
        raise UsageError(str(e)) from None
    except ValueError as e:
        raise UsageError(f"--ref {spec!r}: {e}") from None
    raise UsageError(f"--ref {spec!r}: expected constant:V, steps:t:p,..., csv:FILE or pjm[:DAY]")


DESCRIPTION = ("Close the loop over the population simulator (Section V-B): every window the requested RMS "
               "aggregate (or P_norm) is turned into α by the exact delay calculator or the DNN, the fleet is "
               "simulated and the measured P_norm corrects the next command. α reshapes the ripple (RMS/peak); "
               "the mean aggregate stays sum(P d) whatever α is.")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("loadfollow", description=DESCRIPTION,
                       help="offline load following: choose α per window to follow a utility request")
    p.add_argument("scenario", help="scenario TOML (fleet.law = 'da'); its control.schedule is replaced")
    p.add_argument("--ref", default="pjm", help="constant:V | steps:t:p,t:p,... | csv:FILE | pjm[:DAY] "
                                                "(default pjm: P_base + A r(t), August 1 2017)")
    p.add_argument("--target", choices=["rms_kW", "p_norm"], default="rms_kW",
                   help="the reference is a requested RMS aggregate in kW (default) or P_norm in %%")
    p.add_argument("--p-base", type=float, help="PJM: base power, kW (default: middle of the reachable RMS range)")
    p.add_argument("--amplitude", type=float, help="PJM: regulation capacity A, kW (default: 40%% of the range)")
    p.add_argument("--pjm-time-scale", dest="time_scale", type=float, default=1.0,
                   help="PJM: signal seconds per simulated second (default 1)")
    deprecated_alias(p, "--time-scale", "--pjm-time-scale")
    p.add_argument("--method", choices=["exact", "dnn"], default="exact", help="α from the delay calculator or DNN")
    p.add_argument("--model", help="DNN model (default: the shipped one)")
    p.add_argument("--window", type=float, default=1800.0, help="control window, s (default 1800)")
    p.add_argument("--settle", type=float, default=600.0, help="minimum settling time after a change, s")
    p.add_argument("--gain", type=float, default=0.3, help="integral gain on the P_norm error (default 0.3)")
    p.add_argument("--duration", type=float, help="run length, s (default: the scenario's)")
    p.add_argument("-o", "--out", help="run folder (default runs/loadfollow-<scenario>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--store", help="also record the run in this SQLite telemetry store")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    json_arg(p)
    p.set_defaults(func=_loadfollow, needs=("scipy", "tqdm", "matplotlib"))


def _loadfollow(args: argparse.Namespace) -> int:
    import csv
    import tomllib

    import numpy as np

    from coordinator.delay_calculator import DelayCalculator
    from tclbase.runfolder import atomic_dir, check_run_folder, write_json
    from tclfleet.sim import loadfollow as LF
    from tclfleet.sim.population import build_fleet
    from tclfleet.sim.scenario import ScenarioError, parse_scenario

    try:
        raw = tomllib.loads(Path(args.scenario).read_text())
    except OSError as e:
        raise UsageError(f"cannot read {args.scenario}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"{args.scenario}: not valid TOML: {e}") from None
    try:
        sc = parse_scenario(raw)
    except ScenarioError as e:
        raise UsageError(f"{args.scenario}: {e}") from None
    if sc.law != "da":
        raise UsageError(f"{args.scenario}: load following needs fleet.law = 'da', got {sc.law!r}")
    out = Path(args.out or Path("runs") / f"loadfollow-{sc.name}")
    check_run_folder(out, args.overwrite)   # before the run: exists, or not a run folder of ours -> exit 2
    params = build_fleet(sc, np.random.default_rng(sc.seed))
    calc = DelayCalculator(params.P, params.d)
    ref = parse_reference(args.ref, args.p_base, args.amplitude, calc, args.time_scale)
    cfg = LF.LoadFollowConfig(window_s=args.window, settle_s=args.settle, method=args.method, gain=args.gain,
                              target=args.target, model=args.model)
    try:
        cfg.validate()
        res = LF.run_load_following(raw, ref, cfg, duration=args.duration, progress=not args.no_progress)
    except (ValueError, ScenarioError) as e:
        raise UsageError(str(e)) from None
    band = LF.mean_tracking_band(params.P, params.d, params.R, params.delta)
    with atomic_dir(out, overwrite=args.overwrite) as tmp:
        write_json(tmp / "metrics.json", {**res.metrics, "mean_tracking_band": band, "reference": args.ref})
        with open(tmp / "windows.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(res.windows[0]))
            w.writeheader()
            w.writerows(res.windows)
        LF.plot(res, tmp / "loadfollow.png")
    if args.store:
        from coordinator.store import TelemetryStore

        with TelemetryStore(args.store) as st:
            run_id = st.record_loadfollow(res, name=f"loadfollow-{sc.name}", meta={"reference": args.ref,
                                                                                     "scenario": args.scenario})
        print(f"stored as run {run_id} in {args.store}")
    metrics = {k: v for k, v in res.metrics.items() if k != "comfort"}
    emit(args, {"run_folder": str(out), "metrics": metrics, "mean_tracking_band": band,
                "store_run": run_id if args.store else None},
         f"{json.dumps(metrics, indent=1)}\n"
         f"mean-tracking band by duty modulation within comfort (not simulated): "
         f"{band['low_kW']:.1f} .. {band['high_kW']:.1f} kW (±{band['band_pct']:.1f} %)\nrun folder: {out}")
    return 0
