"""The settings of the coordinator's OpenADR VEN (``[openadr]`` of its TOML file, and the flags over it).

**Transport**: a plain ``http://`` VTN URL or no ``vtn_fingerprint`` (then anyone who answers the
URL commands the fleet) is refused unless ``insecure = true``; ``vtn_ca`` alone (no VEN client
certificate) is honoured: the VTN's TLS certificate is checked against that bundle only, never the
system's CAs (:mod:`coordinator.openadr_ven`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .openadr_events import SHED_LEVELS

# one logger for the VEN's modules: ven_settings gives it a handler, the VEN logs every decision to it
log = logging.getLogger("coordinator.openadr")


@dataclass
class VenConfig:
    """What the VEN needs (``[openadr]`` of the coordinator's TOML file).

    Parameters
    ----------
    vtn_url : str
        The VTN's base URL, e.g. ``https://vtn.example.com/OpenADR2/Simple/2.0b``.
    ven_name : str
        The name this VEN registers under.
    ven_id : str, optional
        A venID the utility assigned (else the VTN assigns one at registration).
    ven_cert, ven_key : str, optional
        PEM certificate and private key: TLS client authentication and XML signatures.
    vtn_ca : str, optional
        PEM CA bundle the VTN's TLS certificate is checked against (required with a certificate).
    vtn_fingerprint : str, optional
        The VTN certificate's fingerprint: incoming messages whose signature does not match are ignored.
    hold_s : float
        Fleet seconds the agents promise their offer for (their ``[law] reg_hold``).
    report_s : int
        Seconds between telemetry reports (a whole number of seconds dividing 60, or a multiple of 60).
    retry_s : float
        Seconds between registration attempts while the VTN is unreachable.
    shed_levels : sequence of float
        Fractions of the committed capacity shed at SIMPLE levels 1, 2, 3 (non-decreasing, in (0, 1]).
    """

    vtn_url: str
    ven_name: str
    ven_id: str | None = None
    ven_cert: str | None = None
    ven_key: str | None = None
    vtn_ca: str | None = None
    vtn_fingerprint: str | None = None
    hold_s: float | None = 600.0      # None: the default (as from an unset flag)
    report_s: int | None = 10
    retry_s: float = 10.0
    shed_levels: Sequence[float] = SHED_LEVELS
    insecure: bool = False            # allow plain http:// and no vtn_fingerprint (a test VTN)
    budget_s: float = 1200.0          # regulated fleet s accepted in any window of budget_window_s
    budget_window_s: float = 3600.0
    max_events: int = 32
    max_intervals: int = 96

    def __post_init__(self) -> None:
        # messages name the flag and the [openadr] field
        if not (isinstance(self.vtn_url, str) and self.vtn_url.startswith(("http://", "https://"))):
            raise ValueError(f"--openadr-vtn (vtn_url) must be an http:// or https:// URL, got {self.vtn_url!r}")
        if not (isinstance(self.ven_name, str) and self.ven_name.strip()):
            raise ValueError("--ven-name (ven_name) must be a non-empty name")
        if (self.ven_cert is None) != (self.ven_key is None):
            raise ValueError("--ven-cert and --ven-key (ven_cert, ven_key) go together: give both or neither")
        if self.ven_cert is not None and self.vtn_ca is None:
            raise ValueError("--ven-cert needs --vtn-ca (vtn_ca): the CA bundle the VTN's TLS certificate is checked against")
        for name in ("ven_cert", "ven_key", "vtn_ca"):
            v = getattr(self, name)
            if v is not None and not Path(v).is_file():
                raise ValueError(f"--{name.replace('_', '-')} ({name}): no such file {v!r}")
        if self.hold_s is None:
            self.hold_s = 600.0
        if self.report_s is None:
            self.report_s = 10
        if not (isinstance(self.hold_s, (int, float)) and self.hold_s > 0 and not math.isnan(self.hold_s)):
            raise ValueError(f"--openadr-hold (hold_s) must be a positive number of fleet seconds, got {self.hold_s!r}")
        r = self.report_s
        if not (isinstance(r, int) and r > 0 and (60 % r == 0 if r < 60 else r % 60 == 0)):
            raise ValueError(f"--openadr-report (report_s) must be whole seconds dividing 60 (or a multiple of 60), "
                             f"got {r!r}")
        if not (math.isfinite(self.retry_s) and self.retry_s > 0):
            raise ValueError(f"retry_s must be positive, got {self.retry_s!r}")
        for name in ("budget_s", "budget_window_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of fleet seconds, got {v!r}")
        if self.budget_s > self.budget_window_s:
            raise ValueError(f"budget_s ({self.budget_s:g}) must not exceed budget_window_s ({self.budget_window_s:g})")
        for name in ("max_events", "max_intervals"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        lv = tuple(float(x) for x in self.shed_levels)
        if len(lv) != 3 or not all(0 < x <= 1 for x in lv) or list(lv) != sorted(lv):
            raise ValueError(f"shed_levels must be 3 non-decreasing fractions in (0, 1], got {self.shed_levels!r}")
        self.shed_levels = lv
        if not self.insecure:
            if self.vtn_url.startswith("http://"):
                raise ValueError(f"--openadr-vtn (vtn_url) {self.vtn_url!r} is plain HTTP: events and reports would "
                                 "travel unauthenticated; use https:// with --vtn-fingerprint, or set [openadr] "
                                 "insecure = true for a test VTN")
            if self.vtn_fingerprint is None:
                raise ValueError("--vtn-fingerprint (vtn_fingerprint) is required: without it any server that answers "
                                 "the VTN URL commands the fleet; or set [openadr] insecure = true for a test VTN")


def ven_settings(args: Any) -> VenConfig:
    """The VEN's settings from ``tclfleet coordinator``'s effective settings (flags over ``[openadr]``).

    Raises :class:`tclbase.errors.UsageError` (exit 2) naming the flag or field, or
    :class:`~tclbase.errors.MissingExtra` naming the ``[openadr]`` extra when openleadr is absent.
    Also sends the VEN's log (every event decision, logger ``coordinator.openadr``) to stderr when nothing
    else handles it."""
    from tclbase.errors import EXTRAS, UsageError, require

    require("coordinator", EXTRAS["openadr"])
    if not args.ven_name:
        raise UsageError("--openadr-vtn needs --ven-name NAME (or [openadr] ven_name)")
    shed = getattr(args, "openadr_shed", None)
    extra = _file_only_settings(args)
    try:
        cfg = VenConfig(vtn_url=args.openadr_vtn, ven_name=args.ven_name, ven_id=args.ven_id, ven_cert=args.ven_cert,
                        ven_key=args.ven_key, vtn_ca=args.vtn_ca, vtn_fingerprint=args.vtn_fingerprint,
                        hold_s=args.openadr_hold, report_s=args.openadr_report,
                        retry_s=getattr(args, "openadr_retry", None) or 10.0,
                        shed_levels=SHED_LEVELS if shed is None else tuple(shed), **extra)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if not log.handlers and not logging.getLogger().handlers:
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        log.addHandler(h)
        log.setLevel(logging.INFO)
    return cfg


FILE_ONLY = ("insecure", "budget_s", "budget_window_s", "max_events", "max_intervals")


def _file_only_settings(args: Any) -> dict[str, Any]:
    """``[openadr]`` fields without a flag (:data:`FILE_ONLY`): from ``args.openadr_<field>`` when a
    caller sets one, else from the ``--config`` file, else the defaults."""
    out: dict[str, Any] = {}
    table = None
    if getattr(args, "config", None):
        import msgspec

        from tclbase.cliutil import load_config
        from tclbase.schema.coordinator import CoordinatorFile

        doc, _ = load_config(args.config, CoordinatorFile)
        table = None if doc.openadr is msgspec.UNSET else doc.openadr
    for name in FILE_ONLY:
        v = getattr(args, f"openadr_{name}", None)
        if v is None and table is not None:
            v = getattr(table, name)
        if v is not None:
            out[name] = v
    return out
