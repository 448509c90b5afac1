"""Offline load following (Section V-B): a control loop over the population simulator.

Every control window (default 30 min) the coordinator

1. reads the utility request for the window — ``P_ref`` as a requested **RMS** aggregate (kW), or
   directly a requested ``P_norm`` (%) — and turns it into a P_norm target
   ``(P_rms(0) − P_ref) / P_rms(0) × 100`` (clipped to what α ∈ [0, 2π/N] can reach);
2. adds an integral correction from the P_norm it *measured* in the previous window;
3. picks α for that P_norm with the exact delay calculator (``method="exact"``) or the DNN
   (``method="dnn"``), and appends ``{t, alpha}`` to the scenario's ``control.schedule``;
4. simulates (tclfleet.sim, deterministic for a seed: the run up to window j is the prefix of
   every later run) and measures ``P_rms`` over the last whole consensus cycles of the window.

What α can and cannot do
------------------------
α only shifts *when* each TCL is ON. The mean aggregate of a frequency-locked fleet is
``Σ P_i d_i`` for every α; what α changes is the ripple — the RMS and the peak of ``P_agg``. The
paper's P_norm is an RMS quantity, and "load following" by α means following a requested RMS
(equivalently ripple/peak) level, at time scales of several TCL cycles (the RMS is only defined
over whole cycles, and the phase lock needs time to move the phases). An instantaneous
regulation signal such as PJM's RegD (2-s steps) is therefore followed only in its window
means; the report states both the window-level and the instantaneous error. Following the
**mean** needs the duty cycle itself to change — in steady state eq. (1) averages to
``T̄ = Ta − d P R``, so a duty shift Δd moves the mean room temperature by ``−P R Δd``; comfort
(``|ΔT̄| ≤ δ/2 − margin``) bounds the band :func:`mean_tracking_band` reports. The population
simulator has no duty/set-point channel yet, so that band is computed, not simulated.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from coordinator.delay_calculator import DelayCalculator
from coordinator.reference import Reference
from tclfleet import metrics as M


@dataclass
class LoadFollowConfig:
    """Controller settings.

    Attributes
    ----------
    window_s : float
        Control window, s (α is changed at most once per window).
    settle_s : float
        Time after an α change before the window's measurement starts, s.
    method : str
        ``"exact"`` (delay calculator) or ``"dnn"``.
    gain : float
        Integral gain on the P_norm error (0 = feed-forward only). The error is integrated only
        from *settled* windows: frequencies locked (relative spread < ``max_f_spread``) and the
        phase lock done moving (see :func:`run_load_following`).
    target : str
        ``"rms_kW"``: the reference is a requested RMS aggregate, kW; ``"p_norm"``: it is P_norm, %.
    model : str, optional
        DNN model stem (default: the shipped model).
    max_f_spread : float
        Largest relative frequency spread ``(f_max − f_min)/f_mean`` of a settled window.
    """

    window_s: float = 1800.0
    settle_s: float = 600.0
    method: str = "exact"
    gain: float = 0.3
    target: str = "rms_kW"
    model: str | None = None
    max_f_spread: float = 1e-3

    def validate(self) -> None:
        if not (self.window_s > 0 and 0 <= self.settle_s < self.window_s):
            raise ValueError("need window_s > 0 and 0 <= settle_s < window_s")
        if self.method not in ("exact", "dnn"):
            raise ValueError(f"method must be 'exact' or 'dnn', got {self.method!r}")
        if self.target not in ("rms_kW", "p_norm"):
            raise ValueError(f"target must be 'rms_kW' or 'p_norm', got {self.target!r}")
        if not (0 <= self.gain <= 2):
            raise ValueError("gain must be in [0, 2]")


@dataclass
class LoadFollowResult:
    sim: Any                          # tclfleet.sim.population.SimResult of the whole run
    windows: list[dict[str, float]]
    metrics: dict[str, Any]
    reference: Reference
    config: LoadFollowConfig
    calc: DelayCalculator
    commands: list[dict[str, Any]] = field(default_factory=list)


def measure_window(t: np.ndarray, p: np.ndarray, t0: float, t1: float, f: float) -> tuple[float, float, float]:
    """RMS, mean and the span used of ``p`` over the last whole cycles (frequency ``f``, Hz) in ``[t0, t1)``.

    Returns ``(rms_kW, mean_kW, span_s)``; falls back to the whole interval if it is shorter than one cycle.
    """
    period = 1.0 / f if f > 0 else (t1 - t0)
    cycles = math.floor((t1 - t0) / period)
    start = t1 - cycles * period if cycles >= 1 else t0
    m = (t >= start - 1e-9) & (t < t1 - 1e-9)
    if not np.any(m):
        raise ValueError(f"no samples in [{start}, {t1})")
    return M.rms(p[m]), float(np.mean(p[m])), float(t1 - start)


def mean_tracking_band(P: np.ndarray, d: np.ndarray, R: np.ndarray, delta: np.ndarray,
                       margin: float = 0.25) -> dict[str, float]:
    """Mean-power band reachable by duty-cycle (set-point) modulation within comfort, steady state.

    Averaging eq. (1) over a cycle gives ``T̄ = Ta − d P R`` (°C); a duty shift ``Δd`` moves the
    mean room temperature by ``−P R Δd``. Keeping ``|ΔT̄| ≤ δ/2 − margin`` bounds
    ``|Δd_i| ≤ (δ_i/2 − margin) / (P_i R_i)`` (and ``d + Δd`` inside (0.02, 0.98)).

    Returns
    -------
    dict
        ``mean_kW`` (Σ P d), ``low_kW``/``high_kW`` (Σ P (d ∓ Δd_max)), and ``band_pct``
        (half-width over the mean, %).
    """
    P, d, R, delta = (np.asarray(x, dtype=float) for x in (P, d, R, delta))
    dd = np.maximum(delta / 2 - margin, 0.0) / (P * R)
    lo = np.clip(d - dd, 0.02, 0.98)
    hi = np.clip(d + dd, 0.02, 0.98)
    mean = float(P @ d)
    return {"mean_kW": mean, "low_kW": float(P @ lo), "high_kW": float(P @ hi),
            "band_pct": float((P @ hi - P @ lo) / 2 / mean * 100), "max_duty_shift": float(dd.max()),
            "comfort_margin_C": margin}


def run_load_following(raw_scenario: dict[str, Any], reference: Reference, cfg: LoadFollowConfig | None = None,
                       duration: float | None = None, progress: bool = False) -> LoadFollowResult:
    """Run the closed loop (module docstring) on a scenario mapping (as loaded from TOML).

    The scenario must use ``law = "da"``; its ``control.slots`` is forced to ``"index"`` (the
    coordinator's slot assignment ``k = 0..N−1``) and its ``control.schedule`` is replaced by the
    controller's. ``duration`` (s) defaults to the scenario's, rounded up to whole windows.
    """
    from tclfleet.sim.population import build_fleet, simulate
    from tclfleet.sim.scenario import parse_scenario

    cfg = cfg or LoadFollowConfig()
    cfg.validate()
    raw = copy.deepcopy(raw_scenario)
    raw.setdefault("control", {})
    raw["control"]["slots"] = "index"
    raw["control"].pop("schedule", None)
    raw["control"]["alpha"] = 0.0
    sc0 = parse_scenario(raw)
    if sc0.law != "da":
        raise ValueError(f"load following needs fleet.law = 'da', got {sc0.law!r}")
    total = float(duration if duration is not None else sc0.duration)
    n_win = max(1, math.ceil(total / cfg.window_s - 1e-9))
    params = build_fleet(sc0, np.random.default_rng(sc0.seed))
    calc = DelayCalculator(params.P, params.d, k=np.arange(sc0.n))
    lo, hi = calc.reachable()
    model = None
    if cfg.method == "dnn":
        from coordinator.dnn import load_model
        model = load_model(cfg.model)

    schedule: list[dict[str, float]] = []
    windows: list[dict[str, float]] = []
    commands: list[dict[str, Any]] = []
    integral = 0.0
    res = None
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_win, desc="load following", unit="window", leave=False, disable=None)
    for j in range(n_win):
        t0, t1 = j * cfg.window_s, (j + 1) * cfg.window_s
        req = reference.window_mean(t0, t1)
        if cfg.target == "rms_kW":
            pn_req = (calc.rms0 - req) / calc.rms0 * 100.0
        else:
            pn_req = req
        pn_target = float(np.clip(pn_req, lo, hi))
        pn_cmd = float(np.clip(pn_target + integral, lo, hi))
        tc = time.perf_counter()
        if model is None:
            alpha = calc.alpha_for(pn_cmd, tol=1e-10, clip=True)
        else:
            alpha = float(model.predict_fleet(params.P, params.d, pn_cmd)[0])
        choose_s = time.perf_counter() - tc
        schedule.append({"t": t0, "alpha": alpha})
        commands.append({"t": t0, "alpha": alpha, "p_norm_cmd": pn_cmd, "p_norm_target": pn_target,
                         "method": cfg.method, "choose_s": choose_s})
        raw["control"]["schedule"] = [dict(s) for s in schedule]
        raw.setdefault("time", {})
        raw["time"]["duration"] = t1
        raw["time"]["steady_after"] = min(cfg.settle_s, t1 / 2)
        sc = parse_scenario(raw)
        res = simulate(sc, progress=False)
        out_i = int(np.searchsorted(res.out_t, t1 - 1e-9, side="left")) - 1
        f_now = float(res.f_stats[max(out_i, 0), 0])
        # how long the phase lock needs to move every TCL onto its new slot (eq. (11) target):
        # the largest phase step min(|Δα| (N−1), π) at the rate limit ρ 2π f, plus 3/κ of exponential approach
        d_alpha = math.pi if j == 0 else abs(alpha - schedule[-2]["alpha"]) * (sc.n - 1)
        rate = sc.law_settings.max_rate_dev * 2 * math.pi * f_now
        t_settle = (min(d_alpha, math.pi) / rate if rate > 0 else math.inf) + (3 / sc.law_settings.lock_gain if sc.law_settings.lock_gain > 0
                                                                               else math.inf)
        start = t0 + max(cfg.settle_s, t_settle)
        # and the consensus of eq. (10) must have locked the frequencies by then
        row = min(int(np.searchsorted(res.out_t, start - 1e-9, side="left")), res.out_t.size - 1)
        fs = res.f_stats[row]
        f_spread = float((fs[3] - fs[2]) / fs[0]) if fs[0] > 0 else math.inf
        settled = f_now > 0 and t1 - start >= 1.0 / f_now and f_spread < cfg.max_f_spread
        rms_w, mean_w, span = measure_window(res.t, res.p_agg, start if settled else t0 + cfg.settle_s, t1, f_now)
        pn_meas = (calc.rms0 - rms_w) / calc.rms0 * 100.0
        if cfg.gain > 0 and settled:
            integral = float(np.clip(integral + cfg.gain * (pn_target - pn_meas), -(hi - lo), hi - lo))
        windows.append({"t0": t0, "t1": t1, "p_ref_kW": req, "p_norm_request": pn_req, "p_norm_target": pn_target,
                        "p_norm_cmd": pn_cmd, "alpha": alpha, "p_rms_kW": rms_w, "p_mean_kW": mean_w,
                        "p_norm_measured": pn_meas, "p_norm_model": float(calc.p_norm(alpha)[0]),
                        "measure_span_s": span, "f_Hz": f_now, "clipped": bool(pn_req != pn_target),
                        "settle_s": t_settle, "f_spread_rel": f_spread, "settled": bool(settled)})
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    assert res is not None
    np.testing.assert_allclose(res.params.d, params.d)  # the controller's model is the simulated fleet
    metrics = _metrics(res, windows, reference, calc, cfg)
    return LoadFollowResult(sim=res, windows=windows, metrics=metrics, reference=reference, config=cfg, calc=calc,
                            commands=commands)


def _metrics(res: Any, windows: list[dict[str, float]], ref: Reference, calc: DelayCalculator,
             cfg: LoadFollowConfig) -> dict[str, Any]:
    w = {k: np.array([x[k] for x in windows]) for k in windows[0]}
    # windows measured after the phase lock settled (window 0 starts from the scenario's random phases)
    ctrl = w["settled"].astype(bool)
    if not np.any(ctrl):
        ctrl = np.ones(ctrl.size, bool)
    pn_err = w["p_norm_measured"] - w["p_norm_target"]
    out: dict[str, Any] = {
        "method": cfg.method, "windows": int(w["t0"].size), "window_s": cfg.window_s, "n": int(calc.n),
        "p_rms0_kW": calc.rms0, "p_rms_min_kW": float(calc.rms(calc.alpha_max)[0]), "mean_sum_Pd_kW": calc.mean_power,
        "p_norm_reachable": list(calc.reachable()),
        "p_norm_mae_pp": float(np.mean(np.abs(pn_err[ctrl]))), "p_norm_max_abs_pp": float(np.max(np.abs(pn_err[ctrl]))),
        "clipped_windows": int(np.sum(w["clipped"])), "settled_windows": int(np.sum(w["settled"])),
        "mean_power_dev_max_pct": float(np.max(np.abs(w["p_mean_kW"] - calc.mean_power)) / calc.mean_power * 100),
        "comfort": res.comfort, "guard_overrides": res.overrides,
    }
    if cfg.target == "rms_kW":
        p_base = float(np.mean(w["p_ref_kW"]))
        target_rms = calc.rms0 * (1 - w["p_norm_target"] / 100)
        out.update({
            "p_base_kW": p_base,
            # eq. (12) at the window level: requested vs measured RMS aggregate
            "rmse_pct_window": M.rmse_pct(w["p_ref_kW"][ctrl], w["p_rms_kW"][ctrl], p_base),
            "relative_error_pct_window": M.relative_error_pct(w["p_ref_kW"][ctrl], w["p_rms_kW"][ctrl]),
            "rmse_pct_window_reachable": M.rmse_pct(target_rms[ctrl], w["p_rms_kW"][ctrl], p_base),
            # eq. (12) on every sample: the instantaneous ripple counts against α
            "rmse_pct_instantaneous": M.rmse_pct(ref(res.t), res.p_agg, p_base),
        })
    return out


def plot(result: LoadFollowResult, path: str | Path) -> Path:
    """P_ref vs P_agg (instantaneous, window RMS, mean), P_norm target vs measured, α — PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res, w = result.sim, result.windows
    th = res.t / 3600
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    ax[0].plot(th, res.p_agg, lw=0.4, color="0.7", label="P_agg (instantaneous)")
    edges = np.array([[x["t0"], x["t1"]] for x in w]).ravel() / 3600
    step = lambda key: np.repeat([x[key] for x in w], 2)  # noqa: E731
    if result.config.target == "rms_kW":
        ax[0].plot(th, result.reference(res.t), lw=0.6, color="C1", alpha=0.6, label="P_ref(t) (requested RMS)")
        ax[0].plot(edges, step("p_ref_kW"), color="C1", lw=1.8, label="P_ref window mean")
    ax[0].plot(edges, step("p_rms_kW"), color="C0", lw=1.8, label="P_agg RMS (measured)")
    ax[0].plot(edges, step("p_mean_kW"), color="C2", lw=1.2, ls="--", label="P_agg mean (≈ Σ P d)")
    ax[0].axhline(result.calc.mean_power, color="C2", lw=0.6, ls=":")
    ax[0].set_ylabel("kW")
    ax[0].legend(fontsize=7, ncol=3, loc="upper right")
    ax[0].set_title(f"Load following by α ({result.config.method}), N = {result.calc.n}")
    ax[1].plot(edges, step("p_norm_target"), color="C1", lw=1.8, label="P_norm target")
    ax[1].plot(edges, step("p_norm_measured"), color="C0", lw=1.5, label="P_norm measured")
    ax[1].plot(edges, step("p_norm_cmd"), color="C3", lw=0.8, ls="--", label="P_norm commanded")
    ax[1].set_ylabel("P_norm, %")
    ax[1].legend(fontsize=7)
    ax[2].plot(edges, np.repeat([x["alpha"] * result.calc.n / (2 * np.pi) for x in w], 2), color="C4")
    ax[2].set_ylabel("α N / 2π")
    ax[2].set_xlabel("time, h")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
