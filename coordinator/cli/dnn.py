"""``tclfleet dnn``: train, evaluate or query the α DNN (Section VII)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tclbase.cliutil import emit, json_arg
from tclbase.errors import UsageError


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
    from coordinator.dnn_dataset import DatasetSpec

    spec = DatasetSpec(n_min=args.n_min, n_max=args.n_max, n_step=args.n_step, n_alpha=args.n_alpha,
                       duty=tuple(args.duty), duty_spread=args.duty_spread, power=tuple(args.power),
                       power_spread=args.power_spread,
                       seed=args.data_seed)
    try:
        spec.validate()
    except ValueError as e:
        raise UsageError(f"dataset: {e}") from None
    return spec


def register(sub: argparse._SubParsersAction) -> None:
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
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    json_arg(t)
    _dataset_args(t, 0)
    t.set_defaults(func=_dnn_train, needs=("torch", "tqdm", "matplotlib"))
    e = ds.add_parser("evaluate", help="metrics of a saved model on a freshly drawn dataset")
    e.add_argument("model", nargs="?", help="model stem/.json/.pt (default: the shipped model)")
    e.add_argument("--fleets", type=int, default=60, help="fleets for the closed-loop P_norm check (default 60)")
    json_arg(e)
    _dataset_args(e, 1)
    e.set_defaults(func=_dnn_evaluate, needs=("torch", "tqdm"))
    q = ds.add_parser("predict", help="α for a fleet size and requested P_norm value(s)")
    q.add_argument("model", nargs="?", help="model stem/.json/.pt (default: the shipped model)")
    q.add_argument("--n", type=int, required=True, help="number of TCLs")
    q.add_argument("--p-norm", type=float, action="append", required=True, help="requested P_norm, %% (repeatable)")
    q.add_argument("--d-mean", type=float, default=0.48, help="mean duty cycle (default 0.48)")
    q.add_argument("--d-std", type=float, default=0.0, help="std of the duty cycles (default 0)")
    q.add_argument("--p-cv", type=float, default=0.0, help="std/mean of the TCL powers (default 0)")
    json_arg(q)
    q.set_defaults(func=_dnn_predict, needs=("torch",))


def _load(path):
    from coordinator.dnn import ModelFileError, load_model

    try:
        return load_model(path)
    except ModelFileError as e:
        raise UsageError(str(e)) from None


def _dnn_train(args: argparse.Namespace) -> int:
    from coordinator import dnn, dnn_dataset, dnn_plots, dnn_training
    from tclbase.runfolder import atomic_dir, check_run_folder, write_json

    if args.epochs < 1 or args.batch_size < 1 or not args.lr > 0:
        raise UsageError("--epochs and --batch-size must be >= 1 and --lr > 0")
    out = Path(args.out)
    check_run_folder(out, args.overwrite)   # before training: exists, or not a run folder of ours -> exit 2
    spec = _spec(args)
    data = dnn_dataset.make_dataset(spec, progress=not args.no_progress)
    tr, te = dnn_dataset.split(data["alpha"].size, 0.3, args.seed)
    archs = ["paper", "mlp"] if args.arch == "both" else [args.arch]
    results, hists = {}, {}
    with atomic_dir(out, overwrite=args.overwrite) as tmp:
        for arch in archs:
            cfg = dnn_training.TrainConfig(arch=arch, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                                           seed=args.seed, threads=args.threads)
            model, hist = dnn_training.train(data, cfg, tr, te, progress=not args.no_progress)
            m = {"test": dnn_training.evaluate(model, data, te), "train": dnn_training.evaluate(model, data, tr),
                 "p_norm_check": dnn_training.p_norm_check(model, spec)}
            model.meta["dataset"] = {**spec.__dict__, "rows": int(data["alpha"].size), "split": "7:3"}
            model.meta["metrics"] = m
            dnn.save_model(model, tmp / f"alpha_{arch}")
            dnn_plots.plot_predictions(model, data, te, tmp / f"pred_{arch}.png")
            results[arch], hists[arch] = m, hist
        dnn_plots.plot_history(hists, tmp / "loss.png")
        dnn_plots.plot_p_norm_curves(tmp / "p_norm_vs_alpha.png", spec=spec)
        write_json(tmp / "metrics.json", {"dataset_rows": int(data["alpha"].size),
                                          "paper_table4": dnn_training.PAPER_TABLE4, "models": results,
                                          "history": hists})
    lines = []
    for arch, m in results.items():
        t, c = m["test"], m["p_norm_check"]
        lines.append(f"{arch:6s} test: RMSE {t['rmse_pct']:.3f} %  MSE {t['mse_pct']:.4f} %  MAE {t['mae_rad']:.3e} "
                     f"rad ({t['mae_deg']:.4f}°)  P_norm error mean {c['p_norm_mae_pp']:.3f} pp, max "
                     f"{c['p_norm_max_abs_pp']:.3f} pp")
    lines.append(f"paper  Table IV: RMSE 3.06 %  MSE 0.09 %  MAE 3.7e-4 rad (0.0214°)   rows: {data['alpha'].size}")
    lines.append(f"run folder: {out}")
    emit(args, {"run_folder": str(out), "dataset_rows": int(data["alpha"].size), "models": results,
                "paper_table4": dnn_training.PAPER_TABLE4}, "\n".join(lines))
    return 0


def _dnn_evaluate(args: argparse.Namespace) -> int:
    from coordinator import dnn_dataset, dnn_training

    model = _load(args.model)
    spec = _spec(args)
    data = dnn_dataset.make_dataset(spec)
    res = {"model": model.arch, "hidden": model.hidden, "dataset_rows": int(data["alpha"].size),
           "alpha": dnn_training.evaluate(model, data),
           "p_norm_check": dnn_training.p_norm_check(model, spec, fleets=args.fleets),
           "paper_table4": dnn_training.PAPER_TABLE4}
    emit(args, res, json.dumps(res, indent=1))   # JSON either way; --json also keeps stdout to it
    return 0


def _dnn_predict(args: argparse.Namespace) -> int:
    import math

    model = _load(args.model)
    if args.n < 1:
        raise UsageError("--n must be >= 1")
    if not all(math.isfinite(p) for p in args.p_norm):
        raise UsageError("--p-norm must be finite")
    a = model.predict(args.n, args.p_norm, args.d_mean, args.d_std, args.p_cv)
    rows = [{"p_norm_pct": p, "alpha_rad": float(ai), "alpha_deg": math.degrees(ai), "x": ai * args.n / (2 * math.pi)}
            for p, ai in zip(args.p_norm, a)]
    emit(args, {"n": args.n, "predictions": rows},
         "\n".join(f"P_norm {r['p_norm_pct']:8.4f} %  ->  alpha = {r['alpha_rad']:.6e} rad = {r['alpha_deg']:.5f} deg"
                   f"  (alpha N / 2pi = {r['x']:.4f})" for r in rows))
    return 0
