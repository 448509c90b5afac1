"""``tclfleet keys`` (command-signing keys), ``tclfleet dnn`` (train/evaluate/predict),
``tclfleet loadfollow`` and ``tclfleet report`` (telemetry store)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclfleet.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    _register_keys(sub)
    _register_delay(sub)
    _register_dnn(sub)
    _register_loadfollow(sub)
    _register_report(sub)


# ------------------------------------------------------------------------------------------ keys

def _register_keys(sub: argparse._SubParsersAction) -> None:
    k = sub.add_parser("keys", help="create or inspect command-signing keys",
                       description="Fleet keys sign the coordinator's α commands (edge_agent.auth). "
                                   "The default, Ed25519, lets agents hold only the public half (written beside "
                                   "the key as <file>.pub); --hmac makes a shared HMAC-SHA256 secret instead "
                                   "(every agent then holds the signing secret). Secret key files must be 0600: "
                                   "one readable by group or others is refused wherever it is loaded.")
    ks = k.add_subparsers(dest="keys_command", metavar="ACTION")
    ks.required = True
    n = ks.add_parser("new", help="generate a key file (0600, atomic; refuses to overwrite)")
    n.add_argument("--out", required=True, help="key file to write, e.g. fleet.key")
    alg = n.add_mutually_exclusive_group()
    alg.add_argument("--ed25519", action="store_true", help="Ed25519 key pair (the default)")
    alg.add_argument("--hmac", action="store_true",
                     help="HMAC-SHA256 shared secret instead (agents then hold the signing secret)")
    n.add_argument("--kid", help="key id (default: the key's fingerprint)")
    n.add_argument("--force", action="store_true", help="overwrite an existing file")
    n.set_defaults(func=_keys_new)
    s = ks.add_parser("show", help="print a key file's algorithm, id and fingerprint (never the secret)")
    s.add_argument("file", help="key file (or .pub)")
    s.add_argument("--json", action="store_true", help="machine-readable output")
    s.set_defaults(func=_keys_show)


def _keys_new(args: argparse.Namespace) -> int:
    from edge_agent.auth import generate_key, save_key

    try:
        key = generate_key("hmac-sha256" if args.hmac else "ed25519", kid=args.kid)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        written = save_key(key, args.out, overwrite=args.force)
    except FileExistsError as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"cannot write {args.out}: {e.strerror}") from None
    for p in written:
        print(f"wrote {p}")
    print(f"alg={key.alg} kid={key.kid} fingerprint={key.fingerprint()}")
    return 0


def _keys_show(args: argparse.Namespace) -> int:
    import base64

    from edge_agent.auth import KeyFileError, load_key

    try:
        key = load_key(args.file)
    except KeyFileError as e:
        raise UsageError(str(e)) from None
    pub = key.public_bytes()
    info = {"file": str(Path(args.file)), "alg": key.alg, "kid": key.kid, "fingerprint": key.fingerprint(),
            "can_sign": key.can_sign, "public": base64.b64encode(pub).decode() if pub else None}
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        for kk, v in info.items():
            if v is not None:
                print(f"{kk}: {v}")
    return 0


# ----------------------------------------------------------------------------------------- delay

def _register_delay(sub: argparse._SubParsersAction) -> None:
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
    print(f"N = {calc.n}, sum(P d) = {calc.mean_power:.4f} kW (mean, any α), P_rms(0) = {calc.rms0:.4f} kW, "
          f"P_rms(2π/N) = {calc.rms(calc.alpha_max)[0]:.4f} kW")
    print(f"reachable P_norm on α ∈ [0, 2π/N = {calc.alpha_max:.6g} rad]: [{lo:.4f}, {hi:.4f}] %, "
          f"monotone on the scan grid: {calc.monotone()}")
    for a in args.alpha or []:
        if not math.isfinite(a):
            raise UsageError("--alpha must be finite")
        lo_p, hi_p = (float(v[0]) for v in peak_power(calc.P, calc.d, calc.k, a))
        print(f"alpha {a:.6e} rad (x = αN/2π = {a * calc.n / (2 * math.pi):.4f}) -> P_norm {calc.p_norm(a)[0]:.4f} %, "
              f"P_rms {calc.rms(a)[0]:.4f} kW, P_agg in [{lo_p:.3f}, {hi_p:.3f}] kW")
    for t in args.p_norm or []:
        try:
            a = calc.alpha_for(t, clip=args.clip)
        except Unreachable as e:
            raise UsageError(str(e)) from None
        except ValueError as e:
            raise UsageError(str(e)) from None
        print(f"P_norm {t:.4f} % -> alpha = {a:.9e} rad = {math.degrees(a):.6f} deg (x = {a * calc.n / (2 * math.pi):.5f})"
              f", achieved {calc.p_norm(a)[0]:.6f} %")
    return 0


# ------------------------------------------------------------------------------------------- dnn

def _dataset_args(p: argparse.ArgumentParser, seed: int) -> None:
    g = p.add_argument_group("dataset (Section VII-A)")
    g.add_argument("--n-min", type=int, default=10, help="smallest fleet (default 10)")
    g.add_argument("--n-max", type=int, default=500, help="largest fleet (default 500)")
    g.add_argument("--n-step", type=int, default=1, help="step in N (default 1)")
    g.add_argument("--n-alpha", type=int, default=100, help="α values per fleet on [0, 2π/N] (default 100)")
    g.add_argument("--duty", type=float, nargs=2, default=(0.42, 0.54), metavar=("LO", "HI"),
                   help="range of the per-fleet duty centre (default 0.42 0.54)")
    g.add_argument("--duty-spread", type=float, default=0.06,
                   help="largest per-fleet half-spread of the duty cycles around the centre (default 0.06)")
    g.add_argument("--power", type=float, nargs=2, default=(1.4, 1.9), metavar=("LO", "HI"),
                   help="range of the per-fleet rated power, kW (default 1.4 1.9)")
    g.add_argument("--power-spread", type=float, default=0.3,
                   help="largest per-fleet relative half-spread of the TCL powers (default 0.3)")
    g.add_argument("--data-seed", type=int, default=seed, help=f"dataset seed (default {seed})")


def _spec(args: argparse.Namespace):
    from coordinator.dnn import DatasetSpec

    spec = DatasetSpec(n_min=args.n_min, n_max=args.n_max, n_step=args.n_step, n_alpha=args.n_alpha,
                       duty=tuple(args.duty), duty_spread=args.duty_spread, power=tuple(args.power),
                       power_spread=args.power_spread,
                       seed=args.data_seed)
    try:
        spec.validate()
    except ValueError as e:
        raise UsageError(f"dataset: {e}") from None
    return spec


def _register_dnn(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("dnn", help="train, evaluate or query the α DNN (Section VII)",
                       description="A neural network that maps a requested P_norm (and the fleet size and duty "
                                   "statistics) to the phase separation α, trained on the exact delay calculator.")
    ds = d.add_subparsers(dest="dnn_command", metavar="ACTION")
    ds.required = True
    t = ds.add_parser("train", help="generate the dataset, train, write a run folder with metrics, plots, models")
    t.add_argument("-o", "--out", default="runs/dnn", help="run folder (default runs/dnn)")
    t.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    t.add_argument("--arch", choices=["paper", "mlp", "both"], default="both", help="architecture(s) (default both)")
    t.add_argument("--epochs", type=int, default=100, help="training epochs (default 100, as the shipped models)")
    t.add_argument("--batch-size", type=int, default=256)
    t.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (default 3e-3)")
    t.add_argument("--seed", type=int, default=0, help="training/split seed")
    t.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    t.add_argument("--no-progress", action="store_true")
    _dataset_args(t, 0)
    t.set_defaults(func=_dnn_train, needs=("torch", "tqdm", "matplotlib"))
    e = ds.add_parser("evaluate", help="metrics of a saved model on a freshly drawn dataset")
    e.add_argument("model", nargs="?", help="model stem/.json/.pt (default: the shipped model)")
    e.add_argument("--fleets", type=int, default=60, help="fleets for the closed-loop P_norm check (default 60)")
    _dataset_args(e, 1)
    e.set_defaults(func=_dnn_evaluate, needs=("torch", "tqdm"))
    q = ds.add_parser("predict", help="α for a fleet size and requested P_norm value(s)")
    q.add_argument("model", nargs="?", help="model stem/.json/.pt (default: the shipped model)")
    q.add_argument("--n", type=int, required=True, help="number of TCLs")
    q.add_argument("--p-norm", type=float, action="append", required=True, help="requested P_norm, %% (repeatable)")
    q.add_argument("--d-mean", type=float, default=0.48, help="mean duty cycle (default 0.48)")
    q.add_argument("--d-std", type=float, default=0.0, help="std of the duty cycles (default 0)")
    q.add_argument("--p-cv", type=float, default=0.0, help="std/mean of the TCL powers (default 0)")
    q.set_defaults(func=_dnn_predict, needs=("torch",))


def _load(path):
    from coordinator.dnn import ModelFileError, load_model

    try:
        return load_model(path)
    except ModelFileError as e:
        raise UsageError(str(e)) from None


def _dnn_train(args: argparse.Namespace) -> int:
    from coordinator import dnn
    from tclfleet.runfolder import atomic_dir, write_json

    if args.epochs < 1 or args.batch_size < 1 or not args.lr > 0:
        raise UsageError("--epochs and --batch-size must be >= 1 and --lr > 0")
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise UsageError(f"run folder {out} exists (use --overwrite or -o)")
    spec = _spec(args)
    data = dnn.make_dataset(spec, progress=not args.no_progress)
    tr, te = dnn.split(data["alpha"].size, 0.3, args.seed)
    archs = ["paper", "mlp"] if args.arch == "both" else [args.arch]
    results, hists = {}, {}
    with atomic_dir(out, overwrite=args.overwrite) as tmp:
        for arch in archs:
            cfg = dnn.TrainConfig(arch=arch, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                                  seed=args.seed, threads=args.threads)
            model, hist = dnn.train(data, cfg, tr, te, progress=not args.no_progress)
            m = {"test": dnn.evaluate(model, data, te), "train": dnn.evaluate(model, data, tr),
                 "p_norm_check": dnn.p_norm_check(model, spec)}
            model.meta["dataset"] = {**spec.__dict__, "rows": int(data["alpha"].size), "split": "7:3"}
            model.meta["metrics"] = m
            dnn.save_model(model, tmp / f"alpha_{arch}")
            dnn.plot_predictions(model, data, te, tmp / f"pred_{arch}.png")
            results[arch], hists[arch] = m, hist
        dnn.plot_history(hists, tmp / "loss.png")
        dnn.plot_p_norm_curves(tmp / "p_norm_vs_alpha.png", spec=spec)
        write_json(tmp / "metrics.json", {"dataset_rows": int(data["alpha"].size), "paper_table4": dnn.PAPER_TABLE4,
                                          "models": results, "history": hists})
    for arch, m in results.items():
        t, c = m["test"], m["p_norm_check"]
        print(f"{arch:6s} test: RMSE {t['rmse_pct']:.3f} %  MSE {t['mse_pct']:.4f} %  MAE {t['mae_rad']:.3e} rad "
              f"({t['mae_deg']:.4f}°)  P_norm error mean {c['p_norm_mae_pp']:.3f} pp, max {c['p_norm_max_abs_pp']:.3f} pp")
    print(f"paper  Table IV: RMSE 3.06 %  MSE 0.09 %  MAE 3.7e-4 rad (0.0214°)   rows: {data['alpha'].size}")
    print(f"run folder: {out}")
    return 0


def _dnn_evaluate(args: argparse.Namespace) -> int:
    from coordinator import dnn

    model = _load(args.model)
    spec = _spec(args)
    data = dnn.make_dataset(spec)
    res = {"model": model.arch, "hidden": model.hidden, "dataset_rows": int(data["alpha"].size),
           "alpha": dnn.evaluate(model, data), "p_norm_check": dnn.p_norm_check(model, spec, fleets=args.fleets),
           "paper_table4": dnn.PAPER_TABLE4}
    print(json.dumps(res, indent=1))
    return 0


def _dnn_predict(args: argparse.Namespace) -> int:
    import math

    model = _load(args.model)
    if args.n < 1:
        raise UsageError("--n must be >= 1")
    if not all(math.isfinite(p) for p in args.p_norm):
        raise UsageError("--p-norm must be finite")
    a = model.predict(args.n, args.p_norm, args.d_mean, args.d_std, args.p_cv)
    for p, ai in zip(args.p_norm, a):
        print(f"P_norm {p:8.4f} %  ->  alpha = {ai:.6e} rad = {math.degrees(ai):.5f} deg  (alpha N / 2pi = "
              f"{ai * args.n / (2 * math.pi):.4f})")
    return 0


# ------------------------------------------------------------------------------------ loadfollow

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


def _register_loadfollow(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "loadfollow", help="offline load following: choose α per window to follow a utility request",
        description="Close the loop over the population simulator (Section V-B): every window the requested "
                    "RMS aggregate (or P_norm) is turned into α by the exact delay calculator or the DNN, the "
                    "fleet is simulated and the measured P_norm corrects the next command. α reshapes the "
                    "ripple (RMS/peak); the mean aggregate stays sum(P d) whatever α is.")
    p.add_argument("scenario", help="scenario TOML (fleet.law = 'da'); its control.schedule is replaced")
    p.add_argument("--ref", default="pjm", help="constant:V | steps:t:p,t:p,... | csv:FILE | pjm[:DAY] "
                                                "(default pjm: P_base + A r(t), August 1 2017)")
    p.add_argument("--target", choices=["rms_kW", "p_norm"], default="rms_kW",
                   help="the reference is a requested RMS aggregate in kW (default) or P_norm in %%")
    p.add_argument("--p-base", type=float, help="PJM: base power, kW (default: middle of the reachable RMS range)")
    p.add_argument("--amplitude", type=float, help="PJM: regulation capacity A, kW (default: 40%% of the range)")
    p.add_argument("--time-scale", type=float, default=1.0, help="PJM: signal seconds per simulated second")
    p.add_argument("--method", choices=["exact", "dnn"], default="exact", help="α from the delay calculator or DNN")
    p.add_argument("--model", help="DNN model (default: the shipped one)")
    p.add_argument("--window", type=float, default=1800.0, help="control window, s (default 1800)")
    p.add_argument("--settle", type=float, default=600.0, help="minimum settling time after a change, s")
    p.add_argument("--gain", type=float, default=0.3, help="integral gain on the P_norm error (default 0.3)")
    p.add_argument("--duration", type=float, help="run length, s (default: the scenario's)")
    p.add_argument("-o", "--out", help="run folder (default runs/loadfollow-<scenario>)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--store", help="also record the run in this SQLite telemetry store")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_loadfollow, needs=("scipy", "tqdm", "matplotlib"))


def _loadfollow(args: argparse.Namespace) -> int:
    import csv
    import tomllib

    import numpy as np

    from coordinator import loadfollow as LF
    from coordinator.delay_calculator import DelayCalculator
    from tclfleet.runfolder import atomic_dir, write_json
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
    if out.exists() and not args.overwrite:
        raise UsageError(f"run folder {out} exists (use --overwrite or -o)")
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
    m = res.metrics
    print(json.dumps({k: v for k, v in m.items() if k != "comfort"}, indent=1))
    print(f"mean-tracking band by duty modulation within comfort (not simulated): "
          f"{band['low_kW']:.1f} .. {band['high_kW']:.1f} kW (±{band['band_pct']:.1f} %)")
    print(f"run folder: {out}")
    return 0


# ---------------------------------------------------------------------------------------- report

DEFAULT_STORE = "runs/tclfleet.db"


def _register_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="render plots and a metrics table of a run from the telemetry store",
                       description="Read one run (by id or name) from the SQLite telemetry store and write a folder "
                                   "with report.md (metrics table, membership events), metrics.json and PNG plots.")
    p.add_argument("run", nargs="?", help="run id or name (default: list the runs)")
    p.add_argument("--store", default=DEFAULT_STORE, help=f"store file (default {DEFAULT_STORE})")
    p.add_argument("-o", "--out", help="report folder (default runs/report-<run id>)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_report, needs=("matplotlib",))


def _report(args: argparse.Namespace) -> int:
    from coordinator.store import StoreError, TelemetryStore, render_report

    try:
        if args.run is None:
            with TelemetryStore(args.store, readonly=True) as st:
                for r in st.runs():
                    print(f"{r['id']:4d}  {r['name']:30s} {r['kind']:12s} started {r['started']:.0f}")
            return 0
        with TelemetryStore(args.store, readonly=True) as st:
            rid = st.run(int(args.run) if args.run.isdigit() else args.run)["id"]
        out = Path(args.out or Path("runs") / f"report-{rid}")
        if out.exists() and not args.overwrite:
            raise UsageError(f"report folder {out} exists (use --overwrite or -o)")
        render_report(args.store, rid, out, overwrite=args.overwrite)
    except StoreError as e:
        raise UsageError(str(e)) from None
    print(f"report: {out / 'report.md'}")
    return 0
