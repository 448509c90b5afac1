"""The coordinator's TOML file (``tclfleet coordinator --config FILE``), declared once.

``tclfleet deploy init`` writes one into the bundle and ``tclfleet deploy install --role coordinator``
renders it with the host's paths (``/etc/tclfleet/coordinator-<fleet>.toml``, the file the systemd
unit passes). Every table and field is optional: a flag of ``tclfleet coordinator`` overrides the
field it names, and what neither gives takes the default below (the flags' defaults). Relative
paths in the file are relative to the file's folder.

``[follow]`` present turns on live load following, ``[regulate]`` present turns on regulation
(``mode`` then becomes ``"regulate"``), exactly as ``--follow`` / ``--regulate`` do.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from msgspec import UNSET, Meta, Struct, UnsetType, field

from edge_agent.modes import MODES

from .core import invalid
from .types import KW, Name, PositiveSeconds

Path_ = Annotated[str, Meta(min_length=1, max_length=4096, description="file path")]
Endpoint = Annotated[str, Meta(min_length=1, max_length=256, description="Zenoh endpoint, e.g. tls/hub:7447")]
Alpha = Annotated[float, Meta(ge=0.0, le=2 * math.pi, description="phase separation, rad")]
Speedup = Annotated[float, Meta(gt=0.0, le=1e6, description="fleet seconds per wall second")]
TimeScale = Annotated[float, Meta(gt=0.0, le=1e6, description="signal seconds per wall second")]
Port = Annotated[int, Meta(ge=0, le=65535, description="TCP port")]
Mode = Literal[MODES]  # type: ignore[valid-type]  # edge_agent.modes


class CoordinatorTable(Struct, forbid_unknown_fields=True):
    """``[coordinator]``: who it is and where it keeps its state."""

    fleet: Name | UnsetType = UNSET         # --fleet (required from the file or the flag)
    key: Path_ | UnsetType = UNSET          # --key: signing key file of `tclfleet keys new`
    store: Path_ = "runs/tclfleet.db"       # --store: SQLite telemetry store
    name: Name = "coordinator"              # --name: run name in the store
    seq_file: Path_ | UnsetType = UNSET     # --seq-file: last sequence number across restarts
    metrics_port: Port | UnsetType = UNSET  # --metrics-port: OpenMetrics on http://ADDR:PORT/metrics (0: free)
    metrics_addr: Annotated[str, Meta(min_length=1, max_length=256)] = "127.0.0.1"   # --metrics-addr
    # --operator-pub (repeatable): Ed25519 public key files of operators whose signed requests
    # (coordinator/requests.py, e.g. from `tclfleet mqtt-gateway`) the coordinator carries out
    operators: Annotated[list[Path_], Meta(max_length=64)] = field(default_factory=list)


class ZenohTable(Struct, forbid_unknown_fields=True):
    """``[zenoh]``: how it reaches the fleet (a config file, endpoints, or both)."""

    config: Path_ | UnsetType = UNSET       # --zenoh-config: JSON5 (TLS, user/password)
    connect: Annotated[list[Endpoint], Meta(max_length=64)] = field(default_factory=list)   # --connect


class CommandsTable(Struct, forbid_unknown_fields=True):
    """``[commands]``: what it signs and how often."""

    mode: Mode = "desync"                   # --mode
    alpha: Literal["flat"] | Alpha = "flat"  # --alpha: "flat" (2π/N) or rad
    speedup: Speedup = 1.0                  # --speedup
    ttl_s: PositiveSeconds = 30.0           # --ttl
    resign_s: PositiveSeconds = 10.0        # --resign

    def __post_init__(self) -> None:
        if self.resign_s >= self.ttl_s:
            raise invalid("range", "resign_s", f"must be shorter than ttl_s ({self.resign_s} >= {self.ttl_s}): "
                                               "commands would lapse")


class FollowTable(Struct, forbid_unknown_fields=True):
    """``[follow]``: live load following of the PJM regulation signal (``--follow pjm``)."""

    signal: Literal["pjm"] = "pjm"
    window_s: PositiveSeconds = 30.0        # --window
    pjm_day: Annotated[str, Meta(min_length=1, max_length=32)] = "0"   # --pjm-day: index or 8/1/2017
    pjm_time_scale: TimeScale = 1.0         # --pjm-time-scale


class RegulateTable(Struct, forbid_unknown_fields=True):
    """``[regulate]``: sign the regulation signal frame (``--regulate SIGNAL``)."""

    signal: Annotated[str, Meta(min_length=1, max_length=4096)]   # pjm, pjm:YYYY-MM-DD:HH or a CSV 't_s, r'
    capacity: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.1          # --capacity: fraction of Σ P d
    capacity_kw: KW | UnsetType = UNSET                              # --capacity-kw (instead of capacity)
    period_s: PositiveSeconds = 2.0                                  # --signal-period


class CoordinatorFile(Struct, forbid_unknown_fields=True):
    """The whole file."""

    coordinator: CoordinatorTable = field(default_factory=CoordinatorTable)
    zenoh: ZenohTable = field(default_factory=ZenohTable)
    commands: CommandsTable = field(default_factory=CommandsTable)
    follow: FollowTable | UnsetType = UNSET
    regulate: RegulateTable | UnsetType = UNSET


__all__ = ["CommandsTable", "CoordinatorFile", "CoordinatorTable", "FollowTable", "RegulateTable", "ZenohTable"]
