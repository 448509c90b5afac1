"""The coordinator's TOML file (``tclfleet coordinator --config FILE``), declared once.

``tclfleet deploy init`` writes one into the bundle and ``tclfleet deploy install --role coordinator``
renders it with the host's paths (``/etc/tclfleet/coordinator-<fleet>.toml``, the file the systemd
unit passes). Every table and field is optional: a flag of ``tclfleet coordinator`` overrides the
field it names, and what neither gives takes the default below (the flags' defaults). Relative
paths in the file are relative to the file's folder.

``[follow]`` present turns on live load following, ``[regulate]`` present turns on regulation
(``mode`` then becomes ``"regulate"``), exactly as ``--follow`` / ``--regulate`` do. ``[openadr]``
present runs an OpenADR 2.0b VEN in the coordinator, as ``--openadr-vtn`` does (the ``[openadr]``
extra; :mod:`coordinator.openadr_ven`).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from msgspec import UNSET, Meta, Struct, UnsetType, field

from tclbase.modes import MODES

from .core import invalid
from .types import KW, Fraction, Name, PositiveSeconds

Path_ = Annotated[str, Meta(min_length=1, max_length=4096, description="file path")]
Endpoint = Annotated[str, Meta(min_length=1, max_length=256, description="Zenoh endpoint, e.g. tls/hub:7447")]
Alpha = Annotated[float, Meta(ge=0.0, le=2 * math.pi, description="phase separation, rad")]
Speedup = Annotated[float, Meta(gt=0.0, le=1e6, description="fleet seconds per wall second")]
TimeScale = Annotated[float, Meta(gt=0.0, le=1e6, description="signal seconds per wall second")]
Port = Annotated[int, Meta(ge=0, le=65535, description="TCP port")]
Mode = Literal[MODES]  # type: ignore[valid-type]  # tclbase.modes
Url = Annotated[str, Meta(pattern=r"\Ahttps?://\S+\Z", max_length=2048, description="http(s) URL")]
VenName = Annotated[str, Meta(min_length=1, max_length=256, description="as registered with the VTN")]
Fingerprint = Annotated[str, Meta(pattern=r"\A[0-9A-Fa-f]{2}(:[0-9A-Fa-f]{2}){1,63}\Z",
                                  description="certificate fingerprint, hex pairs joined by ':'")]


class CoordinatorTable(Struct, forbid_unknown_fields=True):
    """``[coordinator]``: who it is and where it keeps its state."""

    fleet: Name | UnsetType = UNSET         # --fleet (required from the file or the flag)
    key: Path_ | UnsetType = UNSET          # --command-key: signing key file of `tclfleet keys new`
    store: Path_ = "runs/tclfleet.db"       # --store: SQLite telemetry store
    name: Name = "coordinator"              # --run-name: run name in the store
    seq_file: Path_ | UnsetType = UNSET     # --seq-file: last sequence number across restarts
    metrics_port: Port | UnsetType = UNSET  # --metrics-port: OpenMetrics on http://ADDR:PORT/metrics (0: free)
    metrics_addr: Annotated[str, Meta(min_length=1, max_length=256)] = "127.0.0.1"   # --metrics-addr
    # --operator-key (repeatable): Ed25519 public key files of operators whose signed requests
    # (coordinator/requests.py, e.g. from `tclfleet mqtt-gateway`) the coordinator carries out
    operators: Annotated[list[Path_], Meta(max_length=64)] = field(default_factory=list)


class ZenohTable(Struct, forbid_unknown_fields=True):
    """``[zenoh]``: how it reaches the fleet (a config file, endpoints, or both)."""

    config: Path_ | UnsetType = UNSET       # --zenoh-config: JSON5 (TLS, user/password)
    connect: Annotated[list[Endpoint], Meta(max_length=64)] = field(default_factory=list)   # --connect


# coordinator.slots.SlotBook's hold; a fleet scenario's [coordinator] slot_hold_s takes the same type
SlotHold = Annotated[float, Meta(ge=0, le=86400, description=(
    "an absent agent's phase slot is held this long for its return before the layout compacts, "
    "fleet s (the TCLs' clock: wall s x speedup)"))]


class CommandsTable(Struct, forbid_unknown_fields=True):
    """``[commands]``: what it signs and how often."""

    mode: Mode = "desync"                   # --mode
    alpha: Literal["flat"] | Alpha = "flat"  # --alpha: "flat" (2π/N) or rad
    speedup: Speedup = 1.0                  # --speedup
    ttl_s: PositiveSeconds = 30.0           # --ttl
    resign_s: PositiveSeconds = 10.0        # --resign
    slot_hold_s: SlotHold = 60.0            # --slot-hold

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


class OpenADRTable(Struct, forbid_unknown_fields=True):
    """``[openadr]``: an OpenADR 2.0b VEN (``--openadr-vtn URL``): a utility's events become
    regulation set points, opted in only when the fleet can hold them."""

    vtn_url: Url                                      # --openadr-vtn: e.g. https://vtn.example.com/OpenADR2/Simple/2.0b
    ven_name: VenName                                 # --ven-name: the name the utility registered
    ven_id: VenName | UnsetType = UNSET               # --ven-id: a venID the utility assigned (else the VTN's)
    ven_cert: Path_ | UnsetType = UNSET               # --ven-cert: PEM certificate (TLS client, XML signatures)
    ven_key: Path_ | UnsetType = UNSET                # --ven-key: its PEM private key
    vtn_ca: Path_ | UnsetType = UNSET                 # --vtn-ca: CA bundle for the VTN's TLS certificate
    vtn_fingerprint: Fingerprint | UnsetType = UNSET  # --vtn-fingerprint: only messages signed by it count
    hold_s: PositiveSeconds = 600.0                   # --openadr-hold: fleet s the agents hold their offer ([law] reg_hold)
    report_s: Annotated[int, Meta(ge=1, le=86400, description="s")] = 10   # --openadr-report: report period
    retry_s: PositiveSeconds = 10.0                   # registration retry while the VTN is unreachable
    shed_levels: Annotated[list[Fraction], Meta(min_length=3, max_length=3)] = field(
        default_factory=lambda: [1 / 3, 2 / 3, 1.0])  # fractions of capacity shed at SIMPLE levels 1, 2, 3
    # plain http:// or no vtn_fingerprint (anyone who answers the URL would command the fleet) is refused unless
    # this is true (a test VTN on loopback)
    insecure: bool = False
    # regulated time accepted in any window of budget_window_s (fleet s): chained sheds with short gaps
    # cannot keep the fleet regulating for longer than the agents can recover
    budget_s: PositiveSeconds = 1200.0
    budget_window_s: PositiveSeconds = 3600.0
    max_events: Annotated[int, Meta(ge=1, le=1000, description="events")] = 32    # events accepted at once
    max_intervals: Annotated[int, Meta(ge=1, le=10000, description="intervals")] = 96   # intervals of one event

    def __post_init__(self) -> None:
        if not (0 < self.shed_levels[0] <= self.shed_levels[1] <= self.shed_levels[2]):
            raise invalid("range", "shed_levels", f"must be non-decreasing and > 0, got {self.shed_levels}")
        r = self.report_s
        if not (60 % r == 0 if r < 60 else r % 60 == 0):
            raise invalid("range", "report_s", f"must divide 60 or be a multiple of 60 (a cron period), got {r}")
        if (self.ven_cert is UNSET) != (self.ven_key is UNSET):
            raise invalid("schema", "ven_key" if self.ven_key is UNSET else "ven_cert",
                          "ven_cert and ven_key go together")
        if self.budget_s > self.budget_window_s:
            raise invalid("range", "budget_s", f"must not exceed budget_window_s ({self.budget_window_s:g}), "
                          f"got {self.budget_s:g}")


class CoordinatorFile(Struct, forbid_unknown_fields=True):
    """The whole file."""

    coordinator: CoordinatorTable = field(default_factory=CoordinatorTable)
    zenoh: ZenohTable = field(default_factory=ZenohTable)
    commands: CommandsTable = field(default_factory=CommandsTable)
    follow: FollowTable | UnsetType = UNSET
    regulate: RegulateTable | UnsetType = UNSET
    openadr: OpenADRTable | UnsetType = UNSET


__all__ = ["CommandsTable", "CoordinatorFile", "CoordinatorTable", "FollowTable", "OpenADRTable", "RegulateTable",
           "ZenohTable"]
