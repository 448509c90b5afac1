"""Benchmark: α from the DNN vs the exact delay-calculator inverse — accuracy and latency.

Baseline, measured in the same run: the exact inverse (:class:`DelayCalculator` build + bisection).
Both shipped models (``coordinator/models/alpha_paper``, ``alpha_mlp``) are timed on the same
fleets. Prints a table and writes ``benchmarks/results/dnn.json``.

    .venv/bin/python benchmarks/bench_dnn.py [--fleets 40] [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from coordinator import dnn, dnn_dataset, dnn_training
from coordinator.delay_calculator import DelayCalculator

TARGET = 15.0  # requested P_norm, %


def timeit(fn, repeat: int) -> float:
    """Median wall time of ``fn()`` over ``repeat`` calls, s."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleets", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="fewer fleets and repeats")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "dnn.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    fleets = 8 if args.quick else args.fleets
    repeat = 3 if args.quick else 15
    models = {arch: dnn.load_model(dnn.PACKAGED.parent / f"alpha_{arch}") for arch in ("paper", "mlp")}

    # accuracy on a fresh dataset (seed never used for training) and through the exact calculator
    spec = dnn_dataset.DatasetSpec(seed=2024, n_step=7 if args.quick else 1)
    data = dnn_dataset.make_dataset(spec)
    acc = {arch: {"alpha": dnn_training.evaluate(m, data),
                  "p_norm_check": dnn_training.p_norm_check(m, spec, fleets=fleets, targets_per_fleet=10, seed=31)}
           for arch, m in models.items()}

    # latency per single query at several N
    rng = np.random.default_rng(5)
    lat = []
    for n in (10, 100, 500, 2000, 10000):
        P, d = rng.uniform(1.4, 1.9, n), rng.uniform(0.45, 0.51, n)
        k = rng.permutation(n)
        exact = timeit(lambda P=P, d=d, k=k: DelayCalculator(P, d, k=k).alpha_for(TARGET, tol=1e-9),
                       max(1, repeat // 3))
        calc = DelayCalculator(P, d, k=k)
        exact_warm = timeit(lambda calc=calc: calc.alpha_for(TARGET, tol=1e-9), repeat)
        row = {"n": n, "exact_cold_s": exact, "exact_warm_s": exact_warm}
        for arch, m in models.items():
            row[f"{arch}_s"] = timeit(lambda m=m, P=P, d=d: m.predict_fleet(P, d, TARGET), repeat)
            a = float(m.predict_fleet(P, d, TARGET)[0])
            row[f"{arch}_p_norm_err_pp"] = float(calc.p_norm(a)[0] - TARGET)
            row[f"speedup_{arch}_vs_exact_cold"] = exact / row[f"{arch}_s"]
        lat.append(row)
    # batch throughput: 10,000 queries
    m = models["mlp"]
    pn = rng.uniform(1, 25, 10_000)
    batch_s = timeit(lambda: m.predict(200, pn), repeat)

    # closed loop through the population simulator (tclfleet.sim): P_norm steps on the shipped
    # load-following scenario (N = 100, P = 14 kW), α from the exact inverse and from each DNN
    import tomllib

    from coordinator.reference import Steps
    from tclfleet.sim.loadfollow import LoadFollowConfig, run_load_following

    raw = tomllib.loads((Path(__file__).parents[1] / "tclfleet" / "scenarios" / "load_following.toml").read_text())
    steps = Steps([(0, 0.0), (3600, 5.0), (7200, 10.0), (10800, 20.0), (14400, 28.0), (18000, 12.0)])
    loop = {}
    for method, stem in (("exact", None), ("dnn", "alpha_mlp"), ("dnn", "alpha_paper")):
        cfg = LoadFollowConfig(method=method, target="p_norm", gain=0.0,
                               model=None if stem is None else str(dnn.PACKAGED.parent / stem))
        t0 = time.perf_counter()
        lf = run_load_following(raw, steps, cfg, duration=3600.0 if args.quick else None)
        mm = lf.metrics
        loop[stem or "exact"] = {"p_norm_mae_pp": mm["p_norm_mae_pp"], "p_norm_max_abs_pp": mm["p_norm_max_abs_pp"],
                                 "settled_windows": mm["settled_windows"], "windows": mm["windows"],
                                 "mean_power_dev_max_pct": mm["mean_power_dev_max_pct"],
                                 "wall_s": time.perf_counter() - t0}

    res = {"benchmark": "dnn", "python": platform.python_version(), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "quick": args.quick, "dataset_rows": int(data["alpha"].size),
           "paper_table4": dnn_training.PAPER_TABLE4, "accuracy": acc, "latency": lat,
           "mlp_batch_10000_queries_s": batch_s, "closed_loop_sim_feedforward": loop}
    print(f"{'model':6s} {'RMSE%':>8s} {'MSE%':>9s} {'MAE rad':>10s} {'MAE deg':>9s} {'P_norm MAE pp':>14s} "
          f"{'max pp':>8s}")
    print(f"{'paper*':6s} {3.06:8.3f} {0.09:9.4f} {3.7e-4:10.2e} {0.0214:9.4f} {'-':>14s} {'-':>8s}")
    for arch, a in acc.items():
        x, c = a["alpha"], a["p_norm_check"]
        print(f"{arch:6s} {x['rmse_pct']:8.3f} {x['mse_pct']:9.4f} {x['mae_rad']:10.2e} {x['mae_deg']:9.4f} "
              f"{c['p_norm_mae_pp']:14.3f} {c['p_norm_max_abs_pp']:8.3f}")
    c = acc["mlp"]["p_norm_check"]
    print(f"exact  inverse: P_norm max error {c['exact_p_norm_max_abs_pp']:.2e} pp   (* = paper Table IV)")
    print(f"\n{'N':>6s} {'exact cold':>11s} {'exact warm':>11s} {'paper':>9s} {'mlp':>9s} {'mlp speedup':>12s}")
    for r in lat:
        print(f"{r['n']:6d} {r['exact_cold_s'] * 1e3:9.3f}ms {r['exact_warm_s'] * 1e3:9.3f}ms "
              f"{r['paper_s'] * 1e6:7.1f}µs {r['mlp_s'] * 1e6:7.1f}µs {r['speedup_mlp_vs_exact_cold']:11.0f}×")
    print(f"mlp batch of 10,000 queries: {batch_s * 1e3:.2f} ms")
    print("\nclosed loop through tclfleet.sim (feed-forward α, no integral correction), settled windows:")
    for k, v in loop.items():
        print(f"  {k:12s} P_norm error mean {v['p_norm_mae_pp']:.3f} pp, max {v['p_norm_max_abs_pp']:.3f} pp "
              f"({v['settled_windows']}/{v['windows']} windows); mean power moved ≤ {v['mean_power_dev_max_pct']:.2f} %")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
