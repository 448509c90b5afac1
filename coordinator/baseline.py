"""The fleet's baseline and consensus anchor when they move (a fleet that follows the weather).

With a constant ambient every TCL's natural duty and frequency are fixed, and the coordinator takes
the baseline Σ P d and the consensus anchor ``fref`` from the hellos (:class:`coordinator.fleet_view.FleetView`,
``baseline = "hellos"``). Under weather (:mod:`edge_agent.agent_weather`) both drift by the hour, and
what the fleet would have drawn without regulation is not known: **the fleet estimates it**.

``baseline = "fleet"``: each agent predicts its own unregulated draw from its model at the
ambient it sees now (telemetry ``dnat`` × ``Prated``, a real thermostat's own forecast) and the
coordinator signs their sum over the live agents (an agent it has no telemetry from counts with
its hello). Beside it the agents' own estimates of the whole fleet's Σ P d from the gossiped
totals (telemetry ``base``) are summarised by their median (:func:`gossip_baseline`), recorded
with every signal frame as a cross-check (``base_gossip``). ``baseline = "gossip"`` signs that
median itself (falling back to the sum while fewer than half the live agents report one).

Either is what the agents' defences hold the gossiped totals to (the signed ``base`` and
``rated``: :meth:`edge_agent.agent_regulation.Regulation._totals_shape_error`); ``rated`` stays the hellos'
Σ P. The anchor ``fref`` is the mean of the live agents' *current* natural frequencies (telemetry
``fnat``), reports outside :data:`FREF_BAND` of their median left out (:func:`reference_frequency`).

Every function reads the view: call it under the intake's lock.
"""

from __future__ import annotations

import math
import statistics

from .fleet_view import FleetView

BASELINES = ("hellos", "fleet", "gossip")
FREF_BAND = (0.5, 2.0)   # reports outside this band about their median are left out of fref (the agents' f_band)


def predicted_power(view: FleetView) -> tuple[float, float]:
    """(Σ P d, Σ P) of the live agents, kW, each ``d`` the agent's natural duty now (telemetry
    ``dnat``; its hello's ``d`` for an agent not heard from yet), ``P`` its rated power."""
    base = rated = 0.0
    for a in view.live:
        inf, tm = view.info.get(a), view.latest.get(a)
        P = inf["P"] if inf is not None else (tm["Prated"] if tm is not None and "Prated" in tm else None)
        if P is None:
            continue
        d = tm["dnat"] if tm is not None and "dnat" in tm else (inf["d"] if inf is not None else None)
        if d is None:
            continue
        base += P * d
        rated += P
    return base, rated


def gossip_baseline(view: FleetView) -> tuple[float | None, int]:
    """Median of the live agents' gossiped estimates of Σ P d (telemetry ``base``) and how many
    reported one (``None`` without reports)."""
    vals = [tm["base"] for a, tm in view.latest.items() if a in view.live and "base" in tm
            and math.isfinite(tm["base"]) and tm["base"] > 0]
    return (statistics.median(vals) if vals else None), len(vals)


def fleet_power(view: FleetView, baseline: str) -> tuple[float, float]:
    """(baseline, Σ P) as a signal frame carries them, by the ``baseline`` setting (module docstring)."""
    if baseline == "hellos":
        return view.power()
    rated = view.power()[1]
    base, _ = predicted_power(view)
    if baseline == "gossip":
        g, k = gossip_baseline(view)
        if g is not None and 2 * k >= len(view.live):
            base = g
    return base, rated


def reference_frequency(view: FleetView, baseline: str) -> float | None:
    """The consensus anchor ``fref`` (Hz): from the hellos (``"hellos"``), else from the live
    agents' current natural frequencies (telemetry ``fnat``; ``None`` until half report one)."""
    if baseline == "hellos":
        return view.reference_frequency()
    fn = [tm["fnat"] for a, tm in view.latest.items() if a in view.live and tm.get("fnat", 0) > 0]
    if not fn or len(fn) * 2 < len(view.live):
        return view.reference_frequency()
    # the mean of the plausible reports (what the consensus converges to): within FREF_BAND of
    # the median, the band an agent's own gossip is held to. Under weather the natural frequencies
    # spread skewed (units near saturation cycle slowly), and a trimmed mean (the hellos' rule) or
    # a deviation filter sits a per cent or more off the mean the consensus reaches: outside the
    # law's anchor_tol
    med = statistics.median(fn)
    kept = [x for x in fn if FREF_BAND[0] * med <= x <= FREF_BAND[1] * med]
    return float(sum(kept) / len(kept))


def signal_record(view: FleetView, baseline: str) -> dict[str, float | int | str | None]:
    """What a signal record adds beside the signed base: the setting and the gossiped cross-check."""
    if baseline == "hellos":
        return {}
    g, k = gossip_baseline(view)
    return {"base_src": baseline, "base_gossip": g, "base_reports": k, "base_hellos": view.power()[0]}


__all__ = ["BASELINES", "fleet_power", "gossip_baseline", "predicted_power", "reference_frequency", "signal_record"]
