"""How the switching law runs, declared once: the ``[law]`` table of an agent file and of a
scenario, and every :class:`edge_agent.law.LawConfig` (its ``validate`` checks itself against this
table, then the rules that tie fields together, e.g. ``lock_gain · h ≤ 1``)."""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta, Struct

PHASE_MODES = ("locked", "absolute")
ARC_EDGES = ("retreat", "centred")
ARC_ANCHORS = ("centre", "start")
LockOut = Annotated[float, Meta(ge=0.0, le=1e9, description="s")] | Literal["auto"]


def cross_field_error(lock_gain: float | None = None, h: float | None = None, guard_margin: float | None = None,
                      reg_reserve: float | None = None) -> tuple[str, str] | None:
    """The rules that tie law settings together, written once for every table that carries them
    (``LawConfig.validate``, a fleet scenario's ``[law]``, a simulator scenario's ``[control]``):
    ``(field, message)`` of the first one broken, or ``None``.

    * ``lock_gain · h ≤ 1``: the phase lock's correction per control tick ``h = dt · samples_per_tick``
      (the simulator's ``control_step``) never overshoots the phase error;
    * ``0 ≤ reg_reserve ≤ guard_margin``: regulation keeps back part of the guard's margin.

    A rule whose settings are not given (``None``) is not checked."""
    if lock_gain is not None and h is not None and not lock_gain * h <= 1:
        return "lock_gain", f"lock_gain * h (the control tick, dt * samples_per_tick) must be <= 1 (is {lock_gain * h:g})"
    if reg_reserve is not None and guard_margin is not None and not 0 <= reg_reserve <= guard_margin:
        return "reg_reserve", f"must lie in [0, guard_margin = {guard_margin:g}] (is {reg_reserve:g})"
    return None


class LawTable(Struct, forbid_unknown_fields=True):
    """``[law]``: how the switching law runs (``edge_agent.law.LawConfig``; its cross-field rules,
    e.g. ``lock_gain · h ≤ 1``, are checked by ``LawConfig.validate``)."""

    dt: Annotated[float, Meta(gt=0.0, le=3600.0, description="sampling step, s")] = 1.0
    samples_per_tick: Annotated[int, Meta(ge=1, le=1_000_000, description="m; the control tick is h = m dt")] = 10
    phase_mode: Literal[PHASE_MODES] = "locked"  # type: ignore[valid-type]
    lock_gain: Annotated[float, Meta(ge=0.0, le=1e6, description="κ, 1/s")] = 0.01
    max_rate_dev: Annotated[float, Meta(ge=0.0, lt=1.0, description="ρ")] = 0.2
    guard: Annotated[bool, Meta(description="comfort guard on/off")] = True
    guard_margin: Annotated[float, Meta(ge=0.0, le=100.0, description="°C")] = 0.5
    min_on: Annotated[LockOut, Meta(description="compressor lock-out, s; auto: 60 s or half the shorter natural run")] = "auto"
    min_off: Annotated[LockOut, Meta(description="compressor lock-out, s; auto: as min_on")] = "auto"
    max_cycles_per_hour: Annotated[float, Meta(ge=0.0, le=3.6e6, description="0: no limit; lengthens the OFF lock-out")] = 0.0
    arc_edges: Literal[ARC_EDGES] = "retreat"  # type: ignore[valid-type]
    cycle_factor: Annotated[float, Meta(ge=1.0, le=3.0, description="switch cycles at this × the consensus frequency")] = 1.0
    reg_hold: Annotated[float, Meta(gt=0.0, le=1e9, description="s")] = 600.0
    reg_reserve: Annotated[float, Meta(ge=0.0, le=100.0, description="°C")] = 0.1
    arc_anchor: Literal[ARC_ANCHORS] = "centre"  # type: ignore[valid-type]
