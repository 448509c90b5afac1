"""Training the α DNN and the metrics it is judged by.

Metrics (as the paper's Table IV, which evidently reports RMSE and MSE on the min-max-scaled α —
3.06 % and 0.09 % = 0.0306²): RMSE/MSE of scaled α (%), MAE of α in rad and degrees, and, more
useful, the P_norm actually obtained: ``|P_norm(α_pred) − P_norm requested|`` via the exact
calculator.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .delay_calculator import DelayCalculator
from .dnn import ARCHS, TARGETS, AlphaModel, MinMaxScaler, build_network, feature_matrix
from .dnn_dataset import DatasetSpec

PAPER_TABLE4 = {"rmse_pct": 3.06, "mse_pct": 0.09, "mae_rad": 3.7e-4, "mae_deg": 0.0214}


@dataclass
class TrainConfig:
    arch: str = "mlp"
    hidden: list[int] | None = None
    epochs: int = 60
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 0.0
    seed: int = 0
    threads: int = 1


def train(data: dict[str, np.ndarray], cfg: TrainConfig, train_idx: np.ndarray, test_idx: np.ndarray,
          progress: bool = True, log: Callable[[str], None] | None = None) -> tuple[AlphaModel, dict[str, list[float]]]:
    """Train one architecture with Adam on MSE of the scaled target; returns the model and loss history.

    History: per epoch the train and test MSE of the scaled target (what the loss curves plot).
    """
    import torch

    if cfg.arch not in ARCHS:
        raise ValueError(f"unknown architecture {cfg.arch!r}; choose from {list(ARCHS)}")
    torch.manual_seed(cfg.seed)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(max(1, cfg.threads))
    try:
        X = feature_matrix(data, cfg.arch)
        y = np.asarray(data[TARGETS[cfg.arch]], dtype=float)[:, None]
        xs, ys = MinMaxScaler.fit(X[train_idx]), MinMaxScaler.fit(y[train_idx])
        Xt = torch.as_tensor(xs.transform(X), dtype=torch.float32)
        yt = torch.as_tensor(ys.transform(y), dtype=torch.float32)
        net, hidden = build_network(cfg.arch, cfg.hidden)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, cfg.epochs))
        tr = torch.as_tensor(train_idx, dtype=torch.long)
        te = torch.as_tensor(test_idx, dtype=torch.long)
        gen = torch.Generator().manual_seed(cfg.seed)
        hist: dict[str, list[float]] = {"train_mse": [], "test_mse": []}
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=cfg.epochs, desc=f"train {cfg.arch}", unit="epoch", leave=False, disable=None)
        lossf = torch.nn.MSELoss()
        for _ep in range(cfg.epochs):
            net.train()
            perm = tr[torch.randperm(tr.numel(), generator=gen)]
            tot, cnt = 0.0, 0
            for i in range(0, perm.numel(), cfg.batch_size):
                b = perm[i:i + cfg.batch_size]
                opt.zero_grad()
                loss = lossf(net(Xt[b]), yt[b])
                loss.backward()
                opt.step()
                tot += loss.item() * b.numel()
                cnt += b.numel()
            sched.step()
            net.eval()
            with torch.inference_mode():
                test_mse = float(lossf(net(Xt[te]), yt[te])) if te.numel() else float("nan")
            hist["train_mse"].append(tot / max(cnt, 1))
            hist["test_mse"].append(test_mse)
            if bar is not None:
                bar.set_postfix(train=f"{tot / max(cnt, 1):.2e}", test=f"{test_mse:.2e}")
                bar.update(1)
            if log is not None:
                log(f"epoch {_ep + 1}/{cfg.epochs} train_mse={tot / max(cnt, 1):.3e} test_mse={test_mse:.3e}")
        if bar is not None:
            bar.close()
        net.eval()
    finally:
        torch.set_num_threads(prev_threads)
    model = AlphaModel(arch=cfg.arch, hidden=list(hidden), net=net, x_scaler=xs, y_scaler=ys,
                       meta={"train": {"epochs": cfg.epochs, "batch_size": cfg.batch_size, "lr": cfg.lr,
                                       "seed": cfg.seed, "optimizer": "Adam + cosine LR", "loss": "MSE (scaled)"},
                             "history": hist})
    return model, hist


def evaluate(model: AlphaModel, data: dict[str, np.ndarray], idx: np.ndarray | None = None) -> dict[str, float]:
    """Table IV metrics of α on rows ``idx`` (all rows by default).

    RMSE/MSE are of α min-max scaled over the evaluated rows (%, as the paper reads); MAE and
    RMSE of α in rad, MAE in degrees, and MAE of ``x = αN/2π``. The P_norm a predicted α
    actually produces needs the concrete fleet: see :func:`p_norm_check`.
    """
    idx = np.arange(data["alpha"].size) if idx is None else idx
    sub = {k: np.asarray(v)[idx] for k, v in data.items()}
    a_true = sub["alpha"]
    a_pred = model.predict_rows(sub)
    err = a_pred - a_true
    span = float(a_true.max() - a_true.min()) or 1.0
    e_s = err / span
    x_err = (a_pred - a_true) * sub["N"] / (2 * math.pi)
    return {"rows": int(idx.size), "rmse_pct": float(np.sqrt(np.mean(e_s ** 2)) * 100),
            "mse_pct": float(np.mean(e_s ** 2) * 100), "mae_rad": float(np.mean(np.abs(err))),
            "mae_deg": float(np.degrees(np.mean(np.abs(err)))), "rmse_rad": float(np.sqrt(np.mean(err ** 2))),
            "max_abs_err_rad": float(np.max(np.abs(err))), "mae_x": float(np.mean(np.abs(x_err)))}


def p_norm_check(model: AlphaModel, spec: DatasetSpec, fleets: int = 60, targets_per_fleet: int = 10,
                 seed: int = 12345) -> dict[str, float]:
    """Closed loop through the exact calculator: draw fresh fleets, ask for reachable P_norm targets,
    apply the model's α and measure ``|P_norm(α_pred) − target|`` (percentage points).

    Also times the model and the exact inverse per query on the same fleets.
    """
    rng = np.random.default_rng(seed)
    errs, t_dnn, t_exact, exact_errs = [], 0.0, 0.0, []
    q = 0
    for _ in range(fleets):
        n = int(rng.integers(spec.n_min, spec.n_max + 1))
        P, d = spec.draw_fleet(rng, n)
        k = rng.permutation(n)
        t0 = time.perf_counter()
        calc = DelayCalculator(P, d, k=k)
        hi = calc.reachable()[1]
        targets = rng.uniform(0.02 * hi, 0.98 * hi, targets_per_fleet)
        a_exact = calc.alpha_for_many(targets, tol=1e-9)
        t_exact += time.perf_counter() - t0
        t0 = time.perf_counter()
        a_dnn = model.predict_fleet(P, d, targets)
        t_dnn += time.perf_counter() - t0
        errs.append(calc.p_norm(a_dnn) - targets)
        exact_errs.append(calc.p_norm(a_exact) - targets)
        q += targets.size
    e = np.concatenate(errs)
    ee = np.concatenate(exact_errs)
    return {"queries": q, "p_norm_mae_pp": float(np.mean(np.abs(e))), "p_norm_max_abs_pp": float(np.max(np.abs(e))),
            "p_norm_rmse_pp": float(np.sqrt(np.mean(e ** 2))), "exact_p_norm_max_abs_pp": float(np.max(np.abs(ee))),
            "dnn_s_per_query": t_dnn / q, "exact_s_per_query": t_exact / q}
