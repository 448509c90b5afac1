"""The α DNN (Section VII): a network that maps a requested P_norm to α, its scalers and its files.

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

The dataset is :mod:`coordinator.dnn_dataset`, training and the metrics :mod:`coordinator.dnn_training`,
the figures :mod:`coordinator.dnn_plots`.

Files: ``<stem>.pt`` (``torch.save`` of the state dict) and ``<stem>.json`` (architecture,
feature names, scalers, dataset, metrics, SHA-256 of the ``.pt``). :func:`load_model`
validates both and raises :class:`ModelFileError` naming the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tclbase.jsondoc import json_object, numpy_default, one_of

from .dnn_dataset import fleet_features

FORMAT = "tclfleet-alpha-dnn"
FORMAT_VERSION = 1
ARCHS = ("paper", "mlp")
FEATURES = {"paper": ["N", "p_norm"], "mlp": ["inv_N", "p_norm", "d_mean", "d_std", "p_cv"]}
TARGETS = {"paper": "alpha", "mlp": "x"}
PACKAGED = Path(__file__).parent / "models" / "alpha_mlp"


class ModelFileError(ValueError):
    """A model file is missing, corrupt or does not match its metadata."""


def feature_matrix(data: dict[str, np.ndarray], arch: str) -> np.ndarray:
    """The input columns of architecture ``arch`` (:data:`FEATURES`) from a dataset-like dict, one row each."""
    cols = []
    for f in FEATURES[arch]:
        cols.append(1.0 / np.asarray(data["N"], dtype=float) if f == "inv_N" else np.asarray(data[f], dtype=float))
    return np.stack(cols, axis=1)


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
    atomic_write(js, (json.dumps(meta, indent=1, sort_keys=True, default=numpy_default) + "\n").encode(), 0o644,
                 overwrite=True)
    return pt, js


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
        meta = json_object(js.read_bytes(), js, ModelFileError, "valid model metadata file")
    except FileNotFoundError:
        raise ModelFileError(f"{js}: model metadata not found") from None
    except OSError as e:
        raise ModelFileError(f"{js}: not a valid model metadata file ({e})") from None
    one_of(meta, "format", (FORMAT,), js, ModelFileError)
    one_of(meta, "version", (FORMAT_VERSION,), js, ModelFileError)
    arch = one_of(meta, "arch", ARCHS, js, ModelFileError)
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
