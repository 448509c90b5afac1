"""Figures of the α DNN: loss curves, predicted against true α, and P_norm(α) across fleet sizes (PNG)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .delay_calculator import DelayCalculator
from .dnn import AlphaModel
from .dnn_dataset import DatasetSpec


def _pyplot():
    """``matplotlib.pyplot`` on the Agg backend (figures go to files, never to a display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_png(fig, path: str | Path, title: str | None = None) -> Path:
    """Lay ``fig`` out (under the figure title ``title``), write it to ``path`` as PNG (110 dpi) and close it."""
    if title is not None:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def plot_history(histories: dict[str, dict[str, list[float]]], path: str | Path) -> Path:
    """Loss curves (train/test MSE of the scaled target, and RMSE) per model, PNG."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, h in histories.items():
        ep = np.arange(1, len(h["train_mse"]) + 1)
        for key, ls in (("train_mse", "-"), ("test_mse", "--")):
            v = np.asarray(h[key])
            axes[0].semilogy(ep, v, ls, label=f"{name} {key.split('_')[0]}")
            axes[1].semilogy(ep, np.sqrt(v) * 100, ls, label=f"{name} {key.split('_')[0]}")
    axes[0].set_ylabel("MSE (scaled target)")
    axes[1].set_ylabel("RMSE (scaled target), %")
    for ax in axes:
        ax.set_xlabel("epoch")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    return _save_png(fig, path, "α DNN training (Section VII)")


def plot_predictions(model: AlphaModel, data: dict[str, np.ndarray], idx: np.ndarray, path: str | Path) -> Path:
    """α_pred vs α_true (the paper's correlation figure), PNG."""
    plt = _pyplot()
    sub = {k: np.asarray(v)[idx] for k, v in data.items()}
    a = sub["alpha"]
    p = model.predict_rows(sub)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot(a, p, ".", ms=1.5, alpha=0.5)
    ax.plot([0, a.max()], [0, a.max()], "k-", lw=0.8)
    ax.set_xlabel("α true, rad")
    ax.set_ylabel("α predicted, rad")
    ax.set_title(f"{model.arch}: α_pred vs α_true")
    return _save_png(fig, path)


def plot_p_norm_curves(path: str | Path, n_values: tuple[int, ...] = (10, 25, 50, 100, 250, 500),
                       spec: DatasetSpec | None = None) -> Path:
    """P_norm vs α across N (the paper's Fig. "Variation of P_norm vs α across N") and vs x = αN/2π, PNG.

    The right panel shows the collapse onto one curve per duty distribution that motivates the
    ``mlp`` architecture's N-normalised target.
    """
    plt = _pyplot()
    spec = spec or DatasetSpec()
    rng = np.random.default_rng(spec.seed)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for n in n_values:
        P, d = spec.draw_fleet(rng, n)
        calc = DelayCalculator(P, d, k=rng.permutation(n))
        a = np.linspace(0, calc.alpha_max, 200)
        pn = calc.p_norm(a)
        ax[0].plot(a, pn, label=f"N = {n}, d̄ = {d.mean():.3f}")
        ax[1].plot(a * n / (2 * math.pi), pn)
    ax[0].set_xscale("log")
    ax[0].set_xlabel("α, rad")
    ax[1].set_xlabel("x = α N / 2π")
    for a_ in ax:
        a_.set_ylabel("P_norm, %")
        a_.grid(True, alpha=0.3)
    ax[0].legend(fontsize=7)
    return _save_png(fig, path, "Delay calculator: P_norm(α) on [0, 2π/N]")
