"""The coordinator's TOML file (``tclfleet coordinator --config``) as deploy writes it.

``tclfleet deploy init`` puts ``BUNDLE/coordinator.toml`` into the bundle with the paths of an
install at ``/``; the operator edits its settings there (α, load following, regulation).
``tclfleet deploy install --role coordinator`` validates it against
:class:`tclbase.schema.coordinator.CoordinatorFile` and writes the host's copy,
``etc/tclfleet/coordinator-<fleet>.toml``, with the paths of that install (the signing key and the
Zenoh config it installs, the state under ``var/lib/tclfleet``): the file the systemd unit passes.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import msgspec

from tclbase.schema import load_toml
from tclbase.schema.coordinator import (
    CoordinatorFile,
    CoordinatorTable,
    FollowTable,
    OpenADRTable,
    RegulateTable,
    ZenohTable,
)

BUNDLE_FILE = "coordinator.toml"
LAYOUT = ("/etc/tclfleet/", "/var/lib/tclfleet/")   # absolute paths of the install layout: re-rooted

# one comment per field: the flag of `tclfleet coordinator` that overrides it
FLAGS = {
    "coordinator": {"fleet": "--fleet", "key": "--command-key: the signing key `deploy install` puts there",
                    "store": "--store: SQLite telemetry store", "name": "--run-name: run name in the store",
                    "seq_file": "--seq-file: last sequence number across restarts",
                    "metrics_port": "--metrics-port: OpenMetrics on http://ADDR:PORT/metrics",
                    "metrics_addr": "--metrics-addr: address of the metrics endpoint",
                    "operators": "--operator-key: public keys of operators (mqtt-gateway)"},
    "zenoh": {"config": "--zenoh-config: TLS + user/password of principal `coordinator`",
              "connect": "--connect: extra endpoints (the config names its router)"},
    "commands": {"mode": "--mode: free | sync | desync | regulate | thermostat",
                 "alpha": "--alpha: \"flat\" (2π/N) or a phase separation in rad", "speedup": "--speedup",
                 "ttl_s": "--ttl: command lifetime, s", "resign_s": "--resign: re-sign period, s (< ttl_s)",
                 "slot_hold_s": "--slot-hold: an absent agent's phase slot is held this long before the layout compacts, s"},
    "follow": {"signal": "--follow", "window_s": "--window", "pjm_day": "--pjm-day",
               "pjm_time_scale": "--pjm-time-scale"},
    "regulate": {"signal": "--regulate: pjm, pjm:YYYY-MM-DD:HH or a CSV 't_s, r'",
                 "capacity": "--capacity: fraction of the fleet's Σ P d", "capacity_kw": "--capacity-kw",
                 "period_s": "--signal-period"},
    "openadr": {"vtn_url": "--openadr-vtn: the utility's VTN", "ven_name": "--ven-name: the name it registered",
                "ven_id": "--ven-id", "ven_cert": "--ven-cert: PEM certificate", "ven_key": "--ven-key: its key",
                "vtn_ca": "--vtn-ca: CA bundle of the VTN", "vtn_fingerprint": "--vtn-fingerprint",
                "hold_s": "--openadr-hold: fleet s the agents hold their offer", "report_s": "--openadr-report, s",
                "retry_s": "registration retry, s", "shed_levels": "capacity shed at SIMPLE levels 1, 2, 3",
                "insecure": "allow http:// or no vtn_fingerprint (a test VTN only)",
                "budget_s": "regulated fleet s accepted per budget window", "budget_window_s": "that window, fleet s",
                "max_events": "events held at once", "max_intervals": "intervals of one event"},
}
# what an absent optional table would look like (written commented out)
EXAMPLES = {"follow": FollowTable(), "regulate": RegulateTable(signal="pjm:2017-08-01:20"),
            "openadr": OpenADRTable(vtn_url="https://vtn.example.com/OpenADR2/Simple/2.0b", ven_name="tclfleet-ven")}
ABOUT = {"coordinator": "who it is and where it keeps its state", "zenoh": "how it reaches the fleet",
         "commands": "what it signs and how often",
         "follow": "live load following of PJM RegD through α (present: on)",
         "regulate": "regulation: the signed signal frame, agents move their duty (present: on, mode regulate)",
         "openadr": "an OpenADR 2.0b VEN: a utility's events become regulation set points (present: on)"}


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):      # an int field (a port): float fields hold floats already (msgspec converts)
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(type(v))


def _table(name: str, t: msgspec.Struct, commented: bool) -> list[str]:
    pre = "# " if commented else ""
    head = f"{pre}[{name}]"
    lines = [head + " " * max(1, 44 - len(head)) + f"# {ABOUT[name]}"]
    for f in msgspec.structs.fields(t):
        v = getattr(t, f.name)
        if v is msgspec.UNSET:
            continue
        body = f"{pre}{f.name} = {_value(v)}"
        lines.append(body + " " * max(1, 44 - len(body)) + f"# {FLAGS[name][f.name]}")
    return lines


def render(doc: CoordinatorFile, header: str) -> str:
    """The file as TOML with a comment per field (absent [follow] / [regulate] shown commented out)."""
    out = [f"# {line}" if line else "#" for line in header.splitlines()] + [""]
    for f in msgspec.structs.fields(doc):
        t = getattr(doc, f.name)
        out += _table(f.name, EXAMPLES[f.name] if t is msgspec.UNSET else t, commented=t is msgspec.UNSET) + [""]
    text = "\n".join(out)
    msgspec.convert(tomllib.loads(text), CoordinatorFile, strict=True)   # what we write, we read
    return text


HEADER = ("tclfleet coordinator --config FILE (tables: tclbase/schema/coordinator.py). A flag overrides the\n"
          "field it names; relative paths are relative to this file's folder.\n"
          "{where}")


def for_bundle(fleet: str) -> str:
    """``BUNDLE/coordinator.toml``: the defaults, with the paths of an install at ``/``."""
    doc = CoordinatorFile(coordinator=CoordinatorTable(fleet=fleet, key="/etc/tclfleet/keys/command.key",
                                                       store=f"/var/lib/tclfleet/coordinator-{fleet}.db",
                                                       seq_file=f"/var/lib/tclfleet/coordinator-{fleet}.seq"),
                          zenoh=ZenohTable(config="/etc/tclfleet/zenoh/coordinator.json5"))
    return render(doc, HEADER.format(where="Bundle copy: edit the settings here, then `tclfleet deploy install "
                                           "--role coordinator` writes the host's\n/etc/tclfleet/coordinator-"
                                           "<fleet>.toml with that host's paths."))


def _reroot(p: str | msgspec.UnsetType, base: Path) -> str | msgspec.UnsetType:
    if isinstance(p, str) and p.startswith(LAYOUT):
        return str(base / p.lstrip("/"))
    return p


def for_host(bundle_file: Path | None, fleet: str, key: Path, zenoh_config: Path, base: Path) -> str:
    """The host's file: the bundle's settings (or the defaults), this install's key and Zenoh config,
    state paths re-rooted under ``base`` (the install's path root). Raises ``SchemaError``."""
    if bundle_file is not None and bundle_file.is_file():
        doc = load_toml(bundle_file, CoordinatorFile)
    else:
        doc = msgspec.convert(tomllib.loads(for_bundle(fleet)), CoordinatorFile, strict=True)
    co = doc.coordinator
    state = base / "var/lib/tclfleet"
    store = _reroot(co.store, base)
    seq = _reroot(co.seq_file, base) if co.seq_file is not msgspec.UNSET else str(state / f"coordinator-{fleet}.seq")
    doc = msgspec.structs.replace(
        doc, coordinator=msgspec.structs.replace(co, fleet=fleet, key=str(key), store=store, seq_file=seq),
        zenoh=msgspec.structs.replace(doc.zenoh, config=str(zenoh_config)))
    return render(doc, HEADER.format(where=f"Written by `tclfleet deploy install --role coordinator` from the "
                                           f"bundle's {BUNDLE_FILE}:\nedit that copy and re-install."))
