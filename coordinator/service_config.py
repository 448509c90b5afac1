"""The settings of the networked coordinator (:class:`coordinator.service.Coordinator`), checked on creation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from tclbase import keyexpr
from tclbase.modes import MODES
from tclbase.schema.coordinator import CommandsTable


@dataclass
class CoordinatorConfig:
    """What the coordinator needs. ``alpha``: ``"flat"`` (2π/N) or a number (rad)."""

    fleet: str
    key: Any                       # FleetKey | path of a key file | bytes (HMAC secret)
    kid: str | None = None
    mode: str = "desync"
    alpha: str | float = "flat"
    speedup: float = 1.0
    epoch: float | None = None     # unix s of fleet clock zero; default: coordinator start
    ttl_s: float = 30.0
    resign_every_s: float = 10.0
    debounce_s: float = 0.2
    sample_period_s: float = 1.0
    seq_file: str | None = None
    learn_s: float = 1.0           # wall s listening to the fleet before the first command (a restart
                                   # adopts the slots in force from telemetry instead of moving them)
    inbox_items: int = 50_000      # bound of the Zenoh → coordinator queue (frames) ...
    inbox_bytes: int = 32 << 20    # ... and bytes; beyond either, frames are shed and counted
    retry_s: float = 1.0           # a command that could not be signed or sent (disk full) is retried after this
    # an absent agent's slot is held this long (wall s) before the layout compacts (coordinator.slots);
    # default and rule declared once, in [commands] slot_hold_s (tclbase.schema.coordinator)
    slot_hold_s: float = CommandsTable().slot_hold_s
    baseline: str = "hellos"       # the signed baseline and fref: "hellos", or the fleet's estimate
                                   # ("fleet", "gossip") when they move with the weather (coordinator.baseline)

    def __post_init__(self) -> None:
        keyexpr.check_name(self.fleet, "fleet name")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not (self.alpha == "flat" or (isinstance(self.alpha, (int, float)) and math.isfinite(self.alpha)
                                         and 0 <= self.alpha <= 2 * math.pi)):
            raise ValueError(f"alpha must be 'flat' or a number in [0, 2π], got {self.alpha!r}")
        for name in ("speedup", "ttl_s", "resign_every_s", "sample_period_s", "retry_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (isinstance(self.learn_s, (int, float)) and math.isfinite(self.learn_s) and 0 <= self.learn_s <= 60):
            raise ValueError(f"learn_s must be a number of seconds in [0, 60], got {self.learn_s!r}")
        if not (isinstance(self.slot_hold_s, (int, float)) and math.isfinite(self.slot_hold_s) and self.slot_hold_s >= 0):
            raise ValueError(f"slot_hold_s must be a number of seconds >= 0, got {self.slot_hold_s!r}")
        from .baseline import BASELINES
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        if self.resign_every_s >= self.ttl_s:
            raise ValueError("resign_every_s must be shorter than ttl_s (commands would lapse)")
