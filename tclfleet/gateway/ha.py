"""Home Assistant MQTT discovery: the config payloads of the entities the gateway publishes.

One Home Assistant *device* per agent, with a ``climate`` entity (read-only: the fleet is commanded
as a whole, see below) and a ``sensor`` of its power; one device for the fleet, with sensors of the
live agents, P_agg and the regulation capacity up/down the agents offer, and — when the gateway has
an operator key — a ``select`` of the fleet mode, a ``number`` for α and a ``switch`` for
regulation. Discovery topics are ``<prefix>/<component>/<node_id>/<object_id>/config``, retained.

What is deliberately not advertised:

* no ``mode_command_topic`` on an agent's climate entity: coordinator commands are fleet-wide (one
  signed command carries every agent's slot), there is no per-agent mode to set;
* no ``temperature_command_topic``: an agent's set point is its local configuration (``[tcl] Ts``),
  not something any signed command carries, so an advertised set point would be a control that
  does nothing. Set-point modulation of the fleet is what regulation does (``set/regulate``);
* no live regulation score: the PJM score (``coordinator/score.py``) needs the signal and the
  response over an hour of 5-min windows; the gateway does not hold the signal, and a score of a
  few minutes would not be the score.

Mapping of agent state: ``thermostat`` (the local hysteresis thermostat, after a command lapsed)
is Home Assistant's ``cool``; every coordinated mode (``free``, ``sync``, ``desync``,
``regulate``) is ``auto``. The action is ``cooling`` when the compressor is ON, else ``idle``.
"""

from __future__ import annotations

import hashlib
import math
import re
from typing import Any

from tclbase.modes import MODES

HA_MODES = ["auto", "cool"]


def hvac_mode(mode: str) -> str:
    """Home Assistant's HVAC mode for an agent's operating mode."""
    return "cool" if mode == "thermostat" else "auto"


def object_id(name: str) -> str:
    """A discovery object id (``[A-Za-z0-9_-]``) for a fleet or agent name; names with other
    characters (``.``) get a short hash so that ``a.b`` and ``a_b`` stay distinct."""
    clean = re.sub(r"[^A-Za-z0-9_-]", "_", name)
    if clean != name:
        clean += "_" + hashlib.blake2b(name.encode(), digest_size=3).hexdigest()
    return clean


class Topics:
    """Every MQTT topic of one fleet's gateway."""

    def __init__(self, fleet: str, base: str = "tclfleet", prefix: str = "homeassistant") -> None:
        self.fleet, self.prefix = fleet, prefix
        self.root = f"{base}/{fleet}"
        self.node = f"tclfleet_{object_id(fleet)}"
        self.status = f"{self.root}/gateway/status"
        self.counters = f"{self.root}/gateway/counters"
        self.fleet_state = f"{self.root}/fleet/state"
        self.result = f"{self.root}/result"
        self.set_mode = f"{self.root}/set/mode"
        self.set_alpha = f"{self.root}/set/alpha"
        self.set_regulate = f"{self.root}/set/regulate"
        self.commands = f"{self.root}/set/+"

    def agent_state(self, agent: str) -> str:
        return f"{self.root}/agent/{agent}/state"

    def agent_availability(self, agent: str) -> str:
        return f"{self.root}/agent/{agent}/availability"

    def config(self, component: str, obj: str) -> str:
        return f"{self.prefix}/{component}/{self.node}/{obj}/config"


def _origin(version: str) -> dict[str, str]:
    return {"name": "tclfleet", "sw_version": version}


def fleet_device(t: Topics, version: str) -> dict[str, Any]:
    return {"identifiers": [t.node], "name": f"tclfleet {t.fleet}", "manufacturer": "tclfleet",
            "model": "TCL fleet (coordinator)", "sw_version": version}


def agent_configs(t: Topics, agent: str, version: str, has_setpoint: bool) -> dict[str, dict[str, Any]]:
    """``{discovery topic: config}`` of one agent: its climate entity and power sensor."""
    obj = object_id(agent)
    state = t.agent_state(agent)
    device = {"identifiers": [f"{t.node}_{obj}"], "name": f"{t.fleet} {agent}", "manufacturer": "tclfleet",
              "model": "TCL edge agent", "sw_version": version, "via_device": t.node}
    avail = {"availability": [{"topic": t.status}, {"topic": t.agent_availability(agent)}],
             "availability_mode": "all"}
    climate = {"name": None, "unique_id": f"{t.node}_{obj}_climate", "device": device, "origin": _origin(version),
               **avail, "modes": HA_MODES, "mode_state_topic": state, "mode_state_template": "{{ value_json.hvac }}",
               "current_temperature_topic": state, "current_temperature_template": "{{ value_json.T }}",
               "action_topic": state, "action_template": "{{ value_json.action }}",
               "temperature_unit": "C", "precision": 0.1, "min_temp": 5, "max_temp": 45,
               "json_attributes_topic": state, "json_attributes_template": "{{ {'mode': value_json.mode} | tojson }}"}
    if has_setpoint:
        climate.update({"temperature_state_topic": state, "temperature_state_template": "{{ value_json.Ts }}"})
    power = {"name": "Power", "unique_id": f"{t.node}_{obj}_power", "device": device, "origin": _origin(version), **avail,
             "state_topic": state, "value_template": "{{ value_json.P }}", "device_class": "power",
             "unit_of_measurement": "kW", "state_class": "measurement", "suggested_display_precision": 2}
    return {t.config("climate", obj): climate, t.config("sensor", f"{obj}_power"): power}


def fleet_configs(t: Topics, version: str, commands: bool) -> dict[str, dict[str, Any]]:
    """``{discovery topic: config}`` of the fleet device: its sensors and, with ``commands``, the
    mode select, the α number and the regulation switch."""
    dev, fs = fleet_device(t, version), t.fleet_state
    common = {"device": dev, "origin": _origin(version), "availability_topic": t.status}

    def sensor(key: str, name: str, template: str, **extra: Any) -> tuple[str, dict[str, Any]]:
        return t.config("sensor", key), {"name": name, "unique_id": f"{t.node}_{key}", **common, "state_topic": fs,
                                         "value_template": template, "state_class": "measurement", **extra}

    out = dict([
        sensor("live", "Live agents", "{{ value_json.live }}", icon="mdi:account-group"),
        sensor("p_agg", "Aggregate power", "{{ value_json.p_agg }}", device_class="power", unit_of_measurement="kW",
               suggested_display_precision=2),
        sensor("cap_up", "Regulation capacity up", "{{ value_json.cap_up }}", device_class="power",
               unit_of_measurement="kW", suggested_display_precision=2),
        sensor("cap_down", "Regulation capacity down", "{{ value_json.cap_down }}", device_class="power",
               unit_of_measurement="kW", suggested_display_precision=2),
    ])
    if commands:
        out[t.config("select", "mode")] = {"name": "Fleet mode", "unique_id": f"{t.node}_mode", **common,
                                           "command_topic": t.set_mode, "state_topic": fs,
                                           "value_template": "{{ value_json.mode }}", "options": list(MODES)}
        out[t.config("number", "alpha")] = {"name": "Phase separation", "unique_id": f"{t.node}_alpha", **common,
                                            "command_topic": t.set_alpha, "state_topic": fs,
                                            "value_template": "{{ value_json.alpha }}", "min": 0.0,
                                            "max": round(2 * math.pi, 3), "step": 0.001, "mode": "box",
                                            "unit_of_measurement": "rad"}
        out[t.config("switch", "regulate")] = {"name": "Regulation", "unique_id": f"{t.node}_regulate", **common,
                                               "command_topic": t.set_regulate, "state_topic": fs,
                                               "value_template": "{{ 'ON' if value_json.mode == 'regulate' else 'OFF' }}",
                                               "payload_on": "ON", "payload_off": "OFF"}
    return out
