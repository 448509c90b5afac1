"""Data-driven delay calculator (Section VII): a DNN that maps a requested P_norm to α.

Dataset (Section VII-A)
-----------------------
For every fleet size ``N = n_min … n_max`` one heterogeneous fleet is drawn — per fleet a duty
centre ``d_c ~ U[duty]``, a duty half-spread ``w_d ~ U[0, duty_spread]``, a rated power
``P_0 ~ U[power]`` kW and a power half-spread ``w_P ~ U[0, power_spread]``; per TCL
``d ~ U[d_c ± w_d]``, ``P ~ P_0 · U[1 ± w_P]``; random slots — and P_norm is computed **exactly** (:mod:`coordinator.delay_calculator`) at
``n_alpha`` equally spaced α in ``[0, 2π/N]``. With the defaults (N = 10…500, 100 α) that is
491 × 100 = 49,100 rows; the paper states 49,490 = 490 × 101, i.e. probably ``range(10, 500)``
with 101 α values — the same construction.

Columns: ``N, p_norm (%), d_mean, d_std, p_cv`` (features) and ``alpha`` (rad, target), plus
``x = α N / 2π`` (the normalised separation).

Models
------
* ``paper`` — the paper's network: inputs ``(N, P_norm)`` min-max scaled (eq. (13)), two dense
  hidden layers of 2 and 4 nodes (tanh; the paper does not name its activations), linear output
  predicting min-max-scaled α.
* ``mlp`` — tclfleet's choice: the structure of the delay calculator says P_norm is a function
  of ``x = αN/2π`` and the duty distribution (not of N, up to O(1/N)), so it predicts ``x``
  from ``(1/N, P_norm, d_mean, d_std, p_cv)`` with 2 hidden layers of 48 SiLU units and a
  sigmoid output (x ∈ [0, 1]); ``α = 2π x / N``. Scaling the target by N removes the 50×
  range of α across fleet sizes that the paper's network has to learn.

Metrics (as the paper's Table IV, which evidently reports RMSE and MSE on the min-max-scaled α —
3.06 % and 0.09 % = 0.0306²): RMSE/MSE of scaled α (%), MAE of α in rad and degrees, and, more
useful, the P_norm actually obtained: ``|P_norm(α_pred) − P_norm requested|`` via the exact
calculator.

Files: ``<stem>.pt`` (``torch.save`` of the state dict) and ``<stem>.json`` (architecture,
feature names, scalers, dataset, metrics, SHA-256 of the ``.pt``). :func:`load_model`
validates both and raises :class:`ModelFileError` naming the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .delay_calculator import DelayCalculator

FORMAT = "tclfleet-alpha-dnn"
FORMAT_VERSION = 1
ARCHS = ("paper", "mlp")
FEATURES = {"paper": ["N", "p_norm"], "mlp": ["inv_N", "p_norm", "d_mean", "d_std", "p_cv"]}
TARGETS = {"paper": "alpha", "mlp": "x"}
PACKAGED = Path(__file__).parent / "models" / "alpha_mlp"
PAPER_TABLE4 = {"rmse_pct": 3.06, "mse_pct": 0.09, "mae_rad": 3.7e-4, "mae_deg": 0.0214}


class ModelFileError(ValueError):
    """A model file is missing, corrupt or does not match its metadata."""


# ------------------------------------------------------------------------------------ dataset

@dataclass
class DatasetSpec:
    """How a dataset is drawn (all ranges inclusive)."""

    n_min: int = 10
    n_max: int = 500
    n_step: int = 1
    n_alpha: int = 100
    duty: tuple[float, float] = (0.42, 0.54)
    duty_spread: float = 0.06
    power: tuple[float, float] = (1.4, 1.9)
    power_spread: float = 0.3
    seed: int = 0

    def validate(self) -> None:
        if not (2 <= self.n_min <= self.n_max) or self.n_step < 1:
            raise ValueError("need 2 <= n_min <= n_max and n_step >= 1")
        if self.n_alpha < 2:
            raise ValueError("n_alpha must be >= 2")
        lo, hi = self.duty
        if not (0 < lo - self.duty_spread and hi + self.duty_spread < 1 and lo <= hi):
            raise ValueError("duty range ± duty_spread must stay inside (0, 1)")
        if not (0 < self.power[0] <= self.power[1]):
            raise ValueError("power range must be positive")
        if not (0 <= self.duty_spread and 0 <= self.power_spread < 1):
            raise ValueError("need duty_spread >= 0 and 0 <= power_spread < 1")

    def draw_fleet(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """One random fleet of ``n`` TCLs: ``(P kW, d)`` (see the module docstring)."""
        dc, wd = rng.uniform(*self.duty), rng.uniform(0, self.duty_spread)
        p0, wp = rng.uniform(*self.power), rng.uniform(0, self.power_spread)
        d = rng.uniform(dc - wd, dc + wd, n)
        P = p0 * rng.uniform(1 - wp, 1 + wp, n)
        return P, d


def fleet_features(P: np.ndarray, d: np.ndarray) -> dict[str, float]:
    """Summary features of a fleet the DNN sees: ``N``, mean/std of duty, coefficient of variation of P."""
    P, d = np.asarray(P, dtype=float), np.asarray(d, dtype=float)
    return {"N": float(P.size), "d_mean": float(d.mean()), "d_std": float(d.std()),
            "p_cv": float(P.std() / P.mean()) if P.mean() > 0 else 0.0}


def make_dataset(spec: DatasetSpec | None = None, progress: bool = False) -> dict[str, np.ndarray]:
    """Generate the Section VII dataset with the exact delay calculator (see module docstring)."""
    spec = spec or DatasetSpec()
    spec.validate()
    rng = np.random.default_rng(spec.seed)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("N", "p_norm", "d_mean", "d_std", "p_cv", "alpha", "x")}
    ns = range(spec.n_min, spec.n_max + 1, spec.n_step)
    it = ns
    if progress:
        from tqdm import tqdm
        it = tqdm(ns, desc="dataset", unit="fleet", leave=False, disable=None)
    for n in it:
        P, d = spec.draw_fleet(rng, n)
        calc = DelayCalculator(P, d, k=rng.permutation(n), grid=8)
        alphas = np.linspace(0.0, calc.alpha_max, spec.n_alpha)
        pn = calc.p_norm(alphas)
        ff = fleet_features(P, d)
        m = alphas.size
        cols["N"].append(np.full(m, float(n)))
        cols["p_norm"].append(pn)
        for k in ("d_mean", "d_std", "p_cv"):
            cols[k].append(np.full(m, ff[k]))
        cols["alpha"].append(alphas)
        cols["x"].append(alphas * n / (2 * math.pi))
    return {k: np.concatenate(v) for k, v in cols.items()}


def feature_matrix(data: dict[str, np.ndarray], arch: str) -> np.ndarray:
    cols = []
    for f in FEATURES[arch]:
        cols.append(1.0 / np.asarray(data["N"], dtype=float) if f == "inv_N" else np.asarray(data[f], dtype=float))
    return np.stack(cols, axis=1)


def split(n_rows: int, test_fraction: float = 0.3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random 7:3 train/test split of row indices (Section VII-B)."""
    idx = np.random.default_rng(seed).permutation(n_rows)
    n_test = int(round(test_fraction * n_rows))
    return np.sort(idx[n_test:]), np.sort(idx[:n_test])


# ------------------------------------------------------------------------------------- scaler

@dataclass
class MinMaxScaler:
    """Eq. (13): ``X_norm = (X − X_min) / (X_max − X_min)`` per column (constant columns map to 0)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray) -> MinMaxScaler:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        return cls(X.min(axis=0), X.max(axis=0))

    @property
    def span(self) -> np.ndarray:
        s = self.hi - self.lo
        return np.where(s > 0, s, 1.0)

    def transform(self, X: np.ndarray) -> np.ndarray:
        return (np.asarray(X, dtype=float) - self.lo) / self.span

    def inverse(self, Z: np.ndarray) -> np.ndarray:
        return np.asarray(Z, dtype=float) * self.span + self.lo

    def to_json(self) -> dict[str, list[float]]:
        return {"min": np.asarray(self.lo).tolist(), "max": np.asarray(self.hi).tolist()}

    @classmethod
    def from_json(cls, d: Any, width: int, what: str) -> MinMaxScaler:
        try:
            lo, hi = np.asarray(d["min"], dtype=float), np.asarray(d["max"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise ModelFileError(f"{what}: expected {{'min': [...], 'max': [...]}}") from None
        if lo.shape != (width,) or hi.shape != (width,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ModelFileError(f"{what}: expected {width} finite min/max values")
        return cls(lo, hi)


# -------------------------------------------------------------------------------------- models

def build_network(arch: str, hidden: list[int] | None = None):
    """The torch module of an architecture (see module docstring)."""
    import torch.nn as nn

    if arch == "paper":
        hidden = hidden or [2, 4]
        layers: list[nn.Module] = []
        width = len(FEATURES["paper"])
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, 1))
        return nn.Sequential(*layers), hidden
    if arch == "mlp":
        hidden = hidden or [48, 48]
        layers = []
        width = len(FEATURES["mlp"])
        for h in hidden:
            layers += [nn.Linear(width, h), nn.SiLU()]
            width = h
        layers += [nn.Linear(width, 1), nn.Sigmoid()]
        return nn.Sequential(*layers), hidden
    raise ValueError(f"unknown architecture {arch!r}; choose from {list(ARCHS)}")


@dataclass
class AlphaModel:
    """A trained α predictor: network + scalers + metadata."""

    arch: str
    hidden: list[int]
    net: Any
    x_scaler: MinMaxScaler
    y_scaler: MinMaxScaler
    meta: dict[str, Any] = field(default_factory=dict)

    def _raw(self, X: np.ndarray) -> np.ndarray:
        import torch

        Z = torch.as_tensor(self.x_scaler.transform(X), dtype=torch.float32)
        with torch.inference_mode():
            out = self.net(Z).numpy()[:, 0].astype(float)
        return out

    def predict_rows(self, data: dict[str, np.ndarray]) -> np.ndarray:
        """α (rad) for each row of a dataset-like dict (needs the architecture's features)."""
        X = feature_matrix(data, self.arch)
        y = self.y_scaler.inverse(self._raw(X)[:, None])[:, 0]
        n = np.asarray(data["N"], dtype=float)
        if TARGETS[self.arch] == "x":
            alpha = 2 * math.pi * np.clip(y, 0.0, 1.0) / n
        else:
            alpha = y
        return np.clip(alpha, 0.0, 2 * math.pi / n)

    def predict(self, n: int, p_norm: float | np.ndarray, d_mean: float = 0.48, d_std: float = 0.0,
                p_cv: float = 0.0) -> np.ndarray:
        """α (rad) for a fleet of ``n`` TCLs and requested P_norm value(s), %.

        ``d_mean``, ``d_std`` (duty) and ``p_cv`` (std/mean of P) describe the fleet; the
        ``paper`` architecture ignores them.
        """
        pn = np.atleast_1d(np.asarray(p_norm, dtype=float))
        rows = {"N": np.full(pn.size, float(n)), "p_norm": pn, "d_mean": np.full(pn.size, d_mean),
                "d_std": np.full(pn.size, d_std), "p_cv": np.full(pn.size, p_cv)}
        return self.predict_rows(rows)

    def predict_fleet(self, P: np.ndarray, d: np.ndarray, p_norm: float | np.ndarray) -> np.ndarray:
        """α (rad) for a concrete fleet (features computed from its P and d)."""
        f = fleet_features(P, d)
        return self.predict(int(f["N"]), p_norm, f["d_mean"], f["d_std"], f["p_cv"])


# ------------------------------------------------------------------------------------ training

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


# ------------------------------------------------------------------------------------- metrics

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


# ------------------------------------------------------------------------------------ files

def save_model(model: AlphaModel, stem: str | Path, extra: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write ``<stem>.pt`` (state dict) and ``<stem>.json`` (metadata, scalers, SHA-256 of the .pt)."""
    import torch

    from tclbase.atomic import atomic_write

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pt, js = stem.with_suffix(".pt"), stem.with_suffix(".json")
    tmp = pt.with_name(f".{pt.name}.tmp")
    torch.save({k: v.detach().cpu() for k, v in model.net.state_dict().items()}, tmp)
    data = tmp.read_bytes()
    tmp.unlink()
    atomic_write(pt, data, 0o644, overwrite=True)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "arch": model.arch, "hidden": model.hidden,
            "features": FEATURES[model.arch], "target": TARGETS[model.arch],
            "x_scaler": model.x_scaler.to_json(), "y_scaler": model.y_scaler.to_json(),
            "weights": pt.name, "sha256": hashlib.sha256(data).hexdigest(),
            "torch_version": torch.__version__, **{k: v for k, v in model.meta.items() if k != "history"},
            **(extra or {})}
    atomic_write(js, (json.dumps(meta, indent=1, sort_keys=True, default=_jsonable) + "\n").encode(), 0o644,
                 overwrite=True)
    return pt, js


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def load_model(stem: str | Path | None = None) -> AlphaModel:
    """Load ``<stem>.json`` + ``<stem>.pt`` (default: the model shipped in ``coordinator/models``).

    Raises
    ------
    ModelFileError
        Missing file, invalid JSON, unknown format/architecture, weights whose SHA-256 differs
        from the metadata, or a state dict that does not fit the architecture.
    """
    import torch

    stem = Path(stem) if stem is not None else PACKAGED
    if stem.suffix in (".pt", ".json"):
        stem = stem.with_suffix("")
    js, pt = stem.with_suffix(".json"), stem.with_suffix(".pt")
    try:
        meta = json.loads(js.read_text())
    except FileNotFoundError:
        raise ModelFileError(f"{js}: model metadata not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFileError(f"{js}: not a valid model metadata file ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{js}: field 'format' must be {FORMAT!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise ModelFileError(f"{js}: field 'version' = {meta.get('version')!r}, this tclfleet reads {FORMAT_VERSION}")
    arch = meta.get("arch")
    if arch not in ARCHS:
        raise ModelFileError(f"{js}: field 'arch' = {arch!r}: expected one of {list(ARCHS)}")
    if meta.get("features") != FEATURES[arch] or meta.get("target") != TARGETS[arch]:
        raise ModelFileError(f"{js}: features/target {meta.get('features')}/{meta.get('target')} do not match "
                             f"architecture {arch!r} ({FEATURES[arch]}/{TARGETS[arch]})")
    hidden = meta.get("hidden")
    if not (isinstance(hidden, list) and hidden and all(isinstance(h, int) and 0 < h <= 4096 for h in hidden)):
        raise ModelFileError(f"{js}: field 'hidden' must be a list of positive layer widths")
    xs = MinMaxScaler.from_json(meta.get("x_scaler"), len(FEATURES[arch]), f"{js}: field 'x_scaler'")
    ys = MinMaxScaler.from_json(meta.get("y_scaler"), 1, f"{js}: field 'y_scaler'")
    try:
        raw = pt.read_bytes()
    except OSError as e:
        raise ModelFileError(f"{pt}: cannot read weights ({e.strerror})") from None
    if hashlib.sha256(raw).hexdigest() != meta.get("sha256"):
        raise ModelFileError(f"{pt}: SHA-256 does not match {js} (corrupt or from another model)")
    try:
        import io
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a corrupt pickle/zip
        raise ModelFileError(f"{pt}: cannot load weights ({type(e).__name__}: {e})") from None
    net, hidden = build_network(arch, hidden)
    try:
        net.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, AttributeError) as e:
        raise ModelFileError(f"{pt}: weights do not fit architecture {arch} {hidden}: {e}") from None
    net.eval()
    return AlphaModel(arch=arch, hidden=hidden, net=net, x_scaler=xs, y_scaler=ys, meta=meta)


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
