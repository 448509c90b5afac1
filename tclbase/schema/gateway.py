"""The MQTT gateway's TOML file (``tclfleet mqtt-gateway --config FILE``) and the payloads it accepts
on its MQTT command topics, declared once.

Every field is optional in the file; a flag of ``tclfleet mqtt-gateway`` overrides the field it
names. Relative paths are relative to the file's folder. Secrets are never in the file or on the
command line: the broker password is read from ``password_file`` (mode 0600), the operator key from
``operator_key`` (a key file of ``tclfleet keys new``, 0600).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from msgspec import UNSET, Meta, Struct, UnsetType, field

from tclbase.modes import MODES

from .types import Name, PositiveSeconds

Path_ = Annotated[str, Meta(min_length=1, max_length=4096, description="file path")]
Endpoint = Annotated[str, Meta(min_length=1, max_length=256, description="Zenoh endpoint, e.g. tls/hub:7447")]
Topic = Annotated[str, Meta(min_length=1, max_length=128, pattern=r"\A[A-Za-z0-9_.\-/]+\Z",
                            description="MQTT topic prefix (no wildcards)")]
Alpha = Annotated[float, Meta(ge=0.0, le=2 * math.pi, description="phase separation, rad")]
Mode = Literal[MODES]  # type: ignore[valid-type]


class GatewayTable(Struct, forbid_unknown_fields=True):
    """``[gateway]``: the fleet side and the publishing rates.

    Attributes
    ----------
    fleet
        Fleet name (--fleet; required here or as the flag).
    connect
        Zenoh router endpoints (--connect).
    zenoh_config
        Zenoh JSON5 config: TLS, user/password of principal gateway-NAME (--zenoh-config).
    operator_key
        Ed25519 key file signing operator requests (--operator-key); absent: read-only.
    agent_interval_s
        Least time between two state messages of one agent, s (--agent-interval).
    budget_per_s
        MQTT messages per second for the whole gateway, discovery and availability first (--budget).
    fleet_interval_s
        Period of the fleet sensors, s (--fleet-interval).
    request_timeout_s
        How long to wait for the coordinator's reply, s (--request-timeout).
    request_ttl_s
        Validity of a signed request, s (--request-ttl; the coordinator accepts at most 300).
    """

    fleet: Name | UnsetType = UNSET                  # --fleet (required here or as the flag)
    connect: Annotated[list[Endpoint], Meta(max_length=64)] = field(default_factory=list)   # --connect
    zenoh_config: Path_ | UnsetType = UNSET          # --zenoh-config: JSON5 (TLS, user/password)
    operator_key: Path_ | UnsetType = UNSET          # --operator-key: signs requests; absent: read-only
    agent_interval_s: Annotated[float, Meta(ge=0.0, le=86400.0, description=(
        "least time between two state messages of one agent, s"))] = 5.0      # --agent-interval
    budget_per_s: Annotated[float, Meta(gt=0.0, le=1e6, description=(
        "MQTT messages per second for the whole gateway (discovery, availability, state)"))] = 200.0  # --budget
    fleet_interval_s: Annotated[float, Meta(gt=0.0, le=3600.0, description=(
        "period of the fleet sensors, s"))] = 2.0                             # --fleet-interval
    request_timeout_s: PositiveSeconds = 5.0         # how long to wait for the coordinator's reply
    request_ttl_s: Annotated[float, Meta(gt=0.0, le=300.0, description="validity of a signed request, s")] = 30.0


class MqttTable(Struct, forbid_unknown_fields=True):
    """``[mqtt]``: the broker and the topics.

    Attributes
    ----------
    broker
        mqtt://HOST:PORT or mqtts://HOST:PORT, no credentials (--broker).
    username
        Broker user (--username).
    password_file
        File whose first line is the broker password, mode 0600 (--password-file).
    ca_file
        CA bundle verifying an mqtts:// broker; absent: the system's CAs (--ca-file).
    client_id
        MQTT client id; absent: tclfleet-gw-FLEET (--client-id).
    discovery_prefix
        Home Assistant's discovery prefix (--discovery-prefix).
    base_topic
        State and command topics go under BASE/FLEET/ (--base-topic).
    keepalive_s
        MQTT keep-alive, s (--keepalive).
    """

    broker: Annotated[str, Meta(min_length=1, max_length=512, description="mqtt://HOST:PORT or mqtts://HOST:PORT")] = \
        "mqtt://127.0.0.1:1883"                      # --broker
    username: Annotated[str, Meta(min_length=1, max_length=256)] | UnsetType = UNSET   # --username
    password_file: Path_ | UnsetType = UNSET         # --password-file (0600; first line is the password)
    ca_file: Path_ | UnsetType = UNSET               # --ca-file: CA bundle for mqtts:// (default: system CAs)
    client_id: Annotated[str, Meta(min_length=1, max_length=64)] | UnsetType = UNSET   # default tclfleet-gw-<fleet>
    discovery_prefix: Topic = "homeassistant"        # --discovery-prefix (Home Assistant's default)
    base_topic: Topic = "tclfleet"                   # --base-topic: state/command topics under <base>/<fleet>/
    keepalive_s: Annotated[int, Meta(ge=5, le=3600)] = 30


class GatewayFile(Struct, forbid_unknown_fields=True):
    """The whole file."""

    gateway: GatewayTable = field(default_factory=GatewayTable)
    mqtt: MqttTable = field(default_factory=MqttTable)


# ------------------------------------------------------------ what the command topics accept
class ModeCommand(Struct, forbid_unknown_fields=True):
    """``<base>/<fleet>/set/mode``: a mode name (plain text, what a Home Assistant select sends)
    or ``{"mode": ..., "alpha": rad}``."""

    mode: Annotated[Mode, Meta(description="the fleet mode")]
    alpha: Alpha | UnsetType = UNSET


class AlphaCommand(Struct, forbid_unknown_fields=True):
    """``<base>/<fleet>/set/alpha``: α in rad (plain text number), or ``auto`` (the coordinator's policy)."""

    alpha: Alpha | Literal["auto"]


class RegulateCommand(Struct, forbid_unknown_fields=True):
    """``<base>/<fleet>/set/regulate``: ``ON`` or ``OFF`` (what a Home Assistant switch sends)."""

    on: bool


__all__ = ["AlphaCommand", "GatewayFile", "GatewayTable", "ModeCommand", "MqttTable", "RegulateCommand"]
