"""Golden vectors for the C++ core: write their inputs for the firmware drivers, read back the
switch samples, and compare with the Python reference under the stated float32 tolerance.

Tolerance (float32 on AVR, see firmware/README.md): a sample may differ from the reference only
within ±1 sample of a reference switching edge of that TCL, and at most 0.5 % of all samples
may differ.

Regulation vectors (``da_regulation4``) also carry, per tick, each TCL's duty offset ``dd``
(``None``: own duty) and the lock-out configuration (``min_on``/``min_off`` in seconds,
``arc_edges``, ``cycle_factor``, optionally ``arc_anchor``); older vectors lack those keys and mean
"unregulated, no lock-out".
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_agent.law import LawConfig

MAX_MISMATCH_FRAC = 0.005
EDGE_WINDOW = 1
ARC_EDGES = {"retreat": 0, "centred": 1}
ARC_ANCHORS = {"centre": 0, "start": 1}
HELD_SATURATED = 0xFFFFFFFF        # the C++ core's held counter is a saturating uint32


def load(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())


def law_config(config: dict) -> LawConfig:
    """The vector's law configuration as an :class:`edge_agent.law.LawConfig`; a vector without
    ``min_on``/``min_off`` runs without lock-out (module docstring)."""
    return LawConfig(**{"min_on": 0.0, "min_off": 0.0, **config}).validate()


def regulation(config: dict) -> tuple[int, int, int, int, float]:
    """``(min_on, min_off, arc_edges, arc_anchor, cycle_factor)`` as the firmware takes them:
    lock-out in whole samples (``LawConfig.lockout_samples``), arc_edges / arc_anchor as codes
    (0 retreat, 1 centred / 0 centre, 1 start)."""
    cfg = law_config(config)
    on, off = cfg.lockout_samples()
    return on, off, ARC_EDGES[cfg.arc_edges], ARC_ANCHORS[cfg.arc_anchor], float(cfg.cycle_factor)


def has_duty(vec: dict) -> bool:
    return any("dd" in tk for tk in vec["ticks"])


def write_inputs(vec: dict) -> str:
    """Inputs of a golden vector in the text format read by firmware/test/golden_host."""
    c = vec["config"]
    mode = {"locked": 0, "absolute": 1}[c["phase_mode"]]
    on, off, edges, anchor, cf = regulation(c)
    duty = has_duty(vec)
    n = len(vec["tcls"])
    lines = [f"{c['dt']!r} {c['samples_per_tick']} {mode} {c['lock_gain']!r} {c['max_rate_dev']!r} "
             f"{int(bool(c['guard']))} {c['guard_margin']!r} {on} {off} {edges} {anchor} {cf!r}",
             f"{n} {len(vec['ticks'])} {int(duty)}"]
    for p in vec["tcls"]:
        lines.append(" ".join(repr(float(p[k])) for k in ("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat"))
                     + f" {int(p['k'])} {float(p['T0'])!r} {float(p['theta0'])!r}")
    for tk in vec["ticks"]:
        row = [repr(float(x)) for x in [tk["t"], tk["alpha"], *tk["f"]]]
        if duty:
            row += ["nan" if x is None else repr(float(x)) for x in tk.get("dd", [None] * n)]
        lines.append(" ".join(row))
    return "\n".join(lines) + "\n"


def reference(vec: dict) -> dict:
    """The ``expected`` block of a vector recomputed from its inputs with the Python law
    (:func:`edge_agent.law.set_duty` + :func:`edge_agent.law.da_tick`, as ``make_golden.py``): for
    variants of a vector made on the fly (another ``arc_anchor``, ``arc_edges``, ``cycle_factor``)."""
    from edge_agent.law import TCLParams, TCLState, da_tick, set_duty

    cfg = law_config(vec["config"])
    tc = vec["tcls"]
    p = TCLParams(**{k: np.array([x[k] for x in tc], dtype=float)
                     for k in ("P", "R", "C", "Ta", "Ts", "delta", "d", "f_nat")})
    st = TCLState(T=np.array([x["T0"] for x in tc]), s=np.zeros(len(tc)), theta=np.array([x["theta0"] for x in tc]),
                  f=p.f_nat.copy())
    k = np.array([x["k"] for x in tc])
    s_all = []
    for tk in vec["ticks"]:
        st.f = np.array(tk["f"], dtype=float)
        if "dd" in tk:
            dd = tk["dd"]
            if any(x is None for x in dd) and not all(x is None for x in dd):
                raise ValueError("the Python reference takes one kind of duty command per tick (all None or none)")
            set_duty(p, st, None if dd[0] is None else np.array(dd, dtype=float), cfg)
        s_all.append(da_tick(p, st, tk["t"], k, tk["alpha"], cfg).T.tolist())
    return {"s": s_all, "T_end": st.T.tolist(), "theta_end": st.theta.tolist(), "overrides": st.overrides.tolist(),
            "lockouts": st.lockouts.tolist(), "held_end": st.held.tolist(),
            "duty_end": None if st.duty is None else st.duty.tolist(), "arc_end": st.arc.tolist()}


def check_regulation_state(vec: dict, final: dict, tol: float, exact: bool) -> None:
    """Assert the final duty-channel state of a regulation vector: lock-out counts and held
    samples (equal when ``exact``, else within ±1 — a switch one sample off moves them), duty and
    arc offset within ``tol``. ``final``: lists under ``lockouts``, ``held``, ``duty`` (NaN: own d),
    ``arc``."""
    e = vec["expected"]
    slack = 0 if exact else 1
    lock = np.asarray(final["lockouts"], dtype=np.int64)
    assert np.all(np.abs(lock - np.asarray(e["lockouts"])) <= slack), (final["lockouts"], e["lockouts"])
    held_ref = np.minimum(np.asarray(e["held_end"], dtype=np.int64), HELD_SATURATED)
    held = np.asarray(final["held"], dtype=np.int64)
    assert np.all(np.abs(held - held_ref) <= slack), (final["held"], e["held_end"])
    duty_ref = np.full(len(vec["tcls"]), np.nan) if e["duty_end"] is None else np.asarray(e["duty_end"], float)
    np.testing.assert_allclose(np.asarray(final["duty"], dtype=float), duty_ref, atol=tol, equal_nan=True)
    darc = np.angle(np.exp(1j * (np.asarray(final["arc"], dtype=float) - np.asarray(e["arc_end"]))))
    assert np.max(np.abs(darc)) < tol, (final["arc"], e["arc_end"])


def expected_samples(vec: dict) -> np.ndarray:
    """Reference switch states, shape (ticks * m, N)."""
    s = np.asarray(vec["expected"]["s"], dtype=np.int8)       # (ticks, N, m)
    return s.transpose(0, 2, 1).reshape(-1, s.shape[1])


def samples_from_masks(masks: list[list[int]], n: int) -> np.ndarray:
    """Per-tick lists of per-sample bit masks (bit i = TCL i) → array (ticks * m, N)."""
    flat = np.asarray([b for tick in masks for b in tick], dtype=np.int64)
    return ((flat[:, None] >> np.arange(n)[None, :]) & 1).astype(np.int8)


@dataclass
class Comparison:
    samples: int
    mismatches: int
    outside_edge_window: int
    frac: float

    @property
    def ok(self) -> bool:
        return self.outside_edge_window == 0 and self.frac <= MAX_MISMATCH_FRAC

    def as_dict(self) -> dict:
        return {"samples": self.samples, "mismatches": self.mismatches,
                "outside_edge_window": self.outside_edge_window, "mismatch_frac": self.frac, "ok": self.ok}


def compare(ref: np.ndarray, got: np.ndarray, window: int = EDGE_WINDOW) -> Comparison:
    """Count mismatched samples and those farther than ``window`` samples from a reference edge."""
    if ref.shape != got.shape:
        raise ValueError(f"shape mismatch: reference {ref.shape}, firmware {got.shape}")
    diff = ref != got
    edge = np.zeros_like(diff)
    change = np.zeros_like(diff)
    change[1:] = ref[1:] != ref[:-1]                # an edge between sample j-1 and j
    for sh in range(-window, window + 1):
        # samples j-1 and j straddle an edge at j: mark j-1-window .. j+window
        for base in (0, -1):
            off = sh + base
            if off >= 0:
                edge[off:] |= change[:change.shape[0] - off]
            else:
                edge[:off] |= change[-off:]
    outside = diff & ~edge
    n = int(diff.size)
    return Comparison(n, int(diff.sum()), int(outside.sum()), float(diff.sum()) / max(n, 1))


def parse_host_output(text: str, n: int, m: int) -> tuple[np.ndarray, dict]:
    """Parse the stdout of the golden_host driver."""
    lines = text.strip().splitlines()
    ticks = [ln for ln in lines if not ln[:1].isalpha()]
    masks = [[int(ln[2 * j:2 * j + 2], 16) for j in range(m)] for ln in ticks]
    final = {}
    for ln in lines:
        if ln[:1].isalpha():
            key, *vals = ln.split()
            final[key] = [float(v) for v in vals]
    return samples_from_masks(masks, n), final
