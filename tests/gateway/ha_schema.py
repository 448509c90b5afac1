"""A validator of Home Assistant MQTT discovery payloads, for the entity types the gateway publishes.

Written from Home Assistant's documented configuration variables of the MQTT ``climate``, ``sensor``,
``select``, ``number`` and ``switch`` platforms and of MQTT discovery (home-assistant.io,
``integrations/climate.mqtt``, ``sensor.mqtt``, ``select.mqtt``, ``number.mqtt``, ``switch.mqtt``,
``mqtt/#discovery``): the keys each platform knows (abbreviations expanded first, as HA does), their
types, the required ones, enumerated values, the units a ``device_class`` allows, and the rules HA
enforces across fields (``availability`` xor ``availability_topic``; a ``device`` needs
``identifiers`` or ``connections`` and takes effect only with a ``unique_id``; ``min`` < ``max``).
One rule is stricter than HA: a ``*_template`` without its ``*_topic`` is reported, since HA would
silently ignore it. :func:`validate` returns the list of problems (empty: conforms).
"""

from __future__ import annotations

import re
from typing import Any

DISCOVERY_TOPIC = re.compile(r"\A(?P<prefix>[^/#+]+)/(?P<component>[a-z_]+)/(?:(?P<node>[A-Za-z0-9_-]+)/)?"
                             r"(?P<obj>[A-Za-z0-9_-]+)/config\Z")

# abbreviations of MQTT discovery (a subset: those of the keys below)
ABBREVIATIONS = {
    "act_t": "action_topic", "act_tpl": "action_template", "avty": "availability", "avty_mode": "availability_mode",
    "avty_t": "availability_topic", "avty_tpl": "availability_template", "cmd_t": "command_topic",
    "cmd_tpl": "command_template", "curr_temp_t": "current_temperature_topic",
    "curr_temp_tpl": "current_temperature_template", "dev": "device", "dev_cla": "device_class",
    "en": "enabled_by_default", "ent_cat": "entity_category", "exp_aft": "expire_after", "frc_upd": "force_update",
    "ic": "icon", "json_attr_t": "json_attributes_topic", "json_attr_tpl": "json_attributes_template",
    "max_temp": "max_temp", "min_temp": "min_temp", "mode_cmd_t": "mode_command_topic",
    "mode_cmd_tpl": "mode_command_template", "mode_stat_t": "mode_state_topic", "mode_stat_tpl": "mode_state_template",
    "o": "origin", "obj_id": "object_id", "opt": "optimistic", "ops": "options", "pl_avail": "payload_available",
    "pl_not_avail": "payload_not_available", "pl_off": "payload_off", "pl_on": "payload_on", "precision": "precision",
    "qos": "qos", "ret": "retain", "stat_cla": "state_class", "stat_off": "state_off", "stat_on": "state_on",
    "stat_t": "state_topic", "sug_dsp_prc": "suggested_display_precision", "temp_cmd_t": "temperature_command_topic",
    "temp_cmd_tpl": "temperature_command_template", "temp_stat_t": "temperature_state_topic",
    "temp_stat_tpl": "temperature_state_template", "temp_unit": "temperature_unit", "temp_step": "temp_step",
    "uniq_id": "unique_id", "unit_of_meas": "unit_of_measurement", "val_tpl": "value_template",
}
DEVICE_ABBREVIATIONS = {"cu": "configuration_url", "cns": "connections", "ids": "identifiers", "mf": "manufacturer",
                        "mdl": "model", "mdl_id": "model_id", "hw": "hw_version", "sw": "sw_version",
                        "sa": "suggested_area", "sn": "serial_number"}
ORIGIN_ABBREVIATIONS = {"sw": "sw_version", "url": "support_url"}

STR, NUM, INT, BOOL, LIST, MAP = "string", "number", "integer", "boolean", "list", "map"
TPL = STR   # a template is a string to HA's schema

COMMON = {
    "availability": LIST, "availability_mode": STR, "availability_template": TPL, "availability_topic": STR,
    "device": MAP, "enabled_by_default": BOOL, "encoding": STR, "entity_category": STR, "entity_picture": STR,
    "icon": STR, "json_attributes_template": TPL, "json_attributes_topic": STR, "name": (STR, None),
    "object_id": STR, "default_entity_id": STR, "origin": MAP, "payload_available": STR,
    "payload_not_available": STR, "qos": INT, "unique_id": STR,
}
PLATFORMS: dict[str, dict[str, Any]] = {
    "climate": {
        "action_template": TPL, "action_topic": STR, "current_humidity_template": TPL,
        "current_humidity_topic": STR, "current_temperature_template": TPL, "current_temperature_topic": STR,
        "fan_mode_command_template": TPL, "fan_mode_command_topic": STR, "fan_mode_state_template": TPL,
        "fan_mode_state_topic": STR, "fan_modes": LIST, "initial": NUM, "max_humidity": NUM, "max_temp": NUM,
        "min_humidity": NUM, "min_temp": NUM, "mode_command_template": TPL, "mode_command_topic": STR,
        "mode_state_template": TPL, "mode_state_topic": STR, "modes": LIST, "optimistic": BOOL, "payload_off": STR,
        "payload_on": STR, "power_command_template": TPL, "power_command_topic": STR, "precision": NUM,
        "preset_mode_command_template": TPL, "preset_mode_command_topic": STR, "preset_mode_state_topic": STR,
        "preset_mode_value_template": TPL, "preset_modes": LIST, "retain": BOOL, "swing_mode_command_template": TPL,
        "swing_mode_command_topic": STR, "swing_mode_state_template": TPL, "swing_mode_state_topic": STR,
        "swing_modes": LIST, "target_humidity_command_template": TPL, "target_humidity_command_topic": STR,
        "target_humidity_state_template": TPL, "target_humidity_state_topic": STR,
        "temperature_command_template": TPL, "temperature_command_topic": STR,
        "temperature_high_command_template": TPL, "temperature_high_command_topic": STR,
        "temperature_high_state_template": TPL, "temperature_high_state_topic": STR,
        "temperature_low_command_template": TPL, "temperature_low_command_topic": STR,
        "temperature_low_state_template": TPL, "temperature_low_state_topic": STR,
        "temperature_state_template": TPL, "temperature_state_topic": STR, "temperature_unit": STR,
        "temp_step": NUM, "value_template": TPL,
    },
    "sensor": {
        "device_class": (STR, None), "expire_after": INT, "force_update": BOOL, "last_reset_value_template": TPL,
        "options": LIST, "state_class": (STR, None), "state_topic": STR, "suggested_display_precision": INT,
        "unit_of_measurement": (STR, None), "value_template": TPL,
    },
    "select": {"command_template": TPL, "command_topic": STR, "optimistic": BOOL, "options": LIST, "retain": BOOL,
               "state_topic": STR, "value_template": TPL},
    "number": {"command_template": TPL, "command_topic": STR, "device_class": (STR, None), "max": NUM, "min": NUM,
               "mode": STR, "optimistic": BOOL, "payload_reset": STR, "retain": BOOL, "state_topic": STR,
               "step": NUM, "unit_of_measurement": (STR, None), "value_template": TPL},
    "switch": {"command_template": TPL, "command_topic": STR, "device_class": (STR, None), "optimistic": BOOL,
               "payload_off": STR, "payload_on": STR, "retain": BOOL, "state_off": STR, "state_on": STR,
               "state_topic": STR, "value_template": TPL},
}
REQUIRED = {"climate": (), "sensor": ("state_topic",), "select": ("command_topic", "options"),
            "number": ("command_topic",), "switch": ()}
ENUMS = {
    "availability_mode": ("all", "any", "latest"), "entity_category": ("config", "diagnostic"),
    "temperature_unit": ("C", "F"),
    "state_class": ("measurement", "measurement_angle", "total", "total_increasing"),
    "mode": ("auto", "box", "slider"),
}
CLIMATE_MODES = ("auto", "off", "cool", "heat", "dry", "fan_only", "heat_cool")
CLIMATE_PRECISION = (0.1, 0.5, 1.0)
# device classes used by the gateway's entities and the units HA allows for them (sensor/number)
UNITS = {"power": ("mW", "W", "kW", "MW", "GW", "TW", "BTU/h"), "energy": ("Wh", "kWh", "MWh", "GWh", "J", "kJ", "MJ"),
         "temperature": ("°C", "°F", "K")}
SWITCH_CLASSES = ("outlet", "switch")
DEVICE_KEYS = {"configuration_url": STR, "connections": LIST, "hw_version": STR, "identifiers": (LIST, STR),
               "manufacturer": STR, "model": STR, "model_id": STR, "name": STR, "serial_number": STR,
               "suggested_area": STR, "sw_version": STR, "via_device": STR}
ORIGIN_KEYS = {"name": STR, "sw_version": STR, "support_url": STR}
AVAILABILITY_KEYS = {"topic": STR, "payload_available": STR, "payload_not_available": STR, "value_template": TPL}


def _is(v: Any, t: Any) -> bool:
    if isinstance(t, tuple):
        return any(_is(v, x) for x in t)
    if t is None:
        return v is None
    return {STR: lambda: isinstance(v, str), BOOL: lambda: isinstance(v, bool),
            INT: lambda: isinstance(v, int) and not isinstance(v, bool),
            NUM: lambda: isinstance(v, (int, float)) and not isinstance(v, bool),
            LIST: lambda: isinstance(v, list), MAP: lambda: isinstance(v, dict)}[t]()


def _check_keys(where: str, doc: dict, known: dict, problems: list[str]) -> None:
    for k, v in doc.items():
        if k not in known:
            problems.append(f"{where}{k}: not a configuration variable")
        elif not _is(v, known[k]):
            problems.append(f"{where}{k}: expected {known[k]}, got {type(v).__name__}")


def expand(doc: dict) -> dict:
    """The payload with abbreviated keys written out (also in ``device``, ``origin``, ``availability``)."""
    out = {ABBREVIATIONS.get(k, k): v for k, v in doc.items()}
    if isinstance(out.get("device"), dict):
        out["device"] = {DEVICE_ABBREVIATIONS.get(k, k): v for k, v in out["device"].items()}
    if isinstance(out.get("origin"), dict):
        out["origin"] = {ORIGIN_ABBREVIATIONS.get(k, k): v for k, v in out["origin"].items()}
    if isinstance(out.get("availability"), list):
        out["availability"] = [{"topic" if k == "t" else ABBREVIATIONS.get(k, k): v for k, v in a.items()}
                               if isinstance(a, dict) else a for a in out["availability"]]
    return out


def validate(topic: str, payload: Any) -> list[str]:
    """Problems of one discovery message (its topic and its decoded JSON payload); [] when it conforms."""
    problems: list[str] = []
    m = DISCOVERY_TOPIC.match(topic)
    if not m:
        return [f"topic {topic!r}: not <prefix>/<component>/[<node_id>/]<object_id>/config"]
    component = m.group("component")
    if component not in PLATFORMS:
        return [f"component {component!r}: not one this validator knows"]
    if not isinstance(payload, dict):
        return ["payload: not a JSON object"]
    doc = expand(payload)
    _check_keys("", doc, {**COMMON, **PLATFORMS[component]}, problems)
    for k in REQUIRED[component]:
        if k not in doc:
            problems.append(f"{k}: required for {component}")
    for k, allowed in ENUMS.items():
        if k in doc and isinstance(doc[k], str) and (component == "number" or k != "mode") and doc[k] not in allowed:
            problems.append(f"{k}: {doc[k]!r} not one of {allowed}")
    if "qos" in doc and doc["qos"] not in (0, 1, 2):
        problems.append("qos: must be 0, 1 or 2")
    for k, v in doc.items():   # every *_topic a non-empty topic without wildcards
        if k.endswith("_topic") and isinstance(v, str) and (not v or "#" in v or "+" in v):
            problems.append(f"{k}: {v!r} is not a topic to publish or subscribe on")
        if k.endswith("_template") and k != "availability_template" and not k.startswith(("json_attributes",
                                                                                               "last_reset")):
            base = k[: -len("_template")]
            has_topic = any(t in doc for t in (base + "_topic", base + "_state_topic", "state_topic"))
            if not has_topic and not base.endswith("command"):
                problems.append(f"{k}: no topic to apply it to")
    if "json_attributes_template" in doc and "json_attributes_topic" not in doc:
        problems.append("json_attributes_template: no json_attributes_topic")
    # availability
    if "availability" in doc and "availability_topic" in doc:
        problems.append("availability and availability_topic: not both")
    for i, a in enumerate(doc.get("availability", []) if isinstance(doc.get("availability"), list) else []):
        if not isinstance(a, dict):
            problems.append(f"availability[{i}]: not a map")
            continue
        _check_keys(f"availability[{i}].", a, AVAILABILITY_KEYS, problems)
        if "topic" not in a:
            problems.append(f"availability[{i}].topic: required")
    # device and origin
    dev = doc.get("device")
    if isinstance(dev, dict):
        _check_keys("device.", dev, DEVICE_KEYS, problems)
        if not dev.get("identifiers") and not dev.get("connections"):
            problems.append("device: needs identifiers or connections")
        if "unique_id" not in doc:
            problems.append("device: only takes effect with a unique_id")
    org = doc.get("origin")
    if isinstance(org, dict):
        _check_keys("origin.", org, ORIGIN_KEYS, problems)
        if "name" not in org:
            problems.append("origin.name: required")
    # the platforms' own rules
    if component == "climate":
        modes = doc.get("modes", list(CLIMATE_MODES))
        if isinstance(modes, list):
            bad = [x for x in modes if x not in CLIMATE_MODES]
            if bad:
                problems.append(f"modes: {bad} not HVAC modes {CLIMATE_MODES}")
        if "precision" in doc and doc["precision"] not in CLIMATE_PRECISION:
            problems.append(f"precision: must be one of {CLIMATE_PRECISION}")
        if _is(doc.get("min_temp"), NUM) and _is(doc.get("max_temp"), NUM) and doc["min_temp"] >= doc["max_temp"]:
            problems.append("min_temp: must be below max_temp")
    if component in ("sensor", "number"):
        dc, unit = doc.get("device_class"), doc.get("unit_of_measurement")
        if dc is not None:
            if dc not in UNITS:
                problems.append(f"device_class: {dc!r} not a class this validator knows")
            elif unit not in UNITS[dc]:
                problems.append(f"unit_of_measurement: {unit!r} is not a unit of device_class {dc!r} {UNITS[dc]}")
        if component == "sensor" and doc.get("state_class") is not None and "options" in doc:
            problems.append("options: an enum sensor has no state_class")
        if component == "sensor" and "suggested_display_precision" in doc and doc["suggested_display_precision"] < 0:
            problems.append("suggested_display_precision: must be >= 0")
    if component == "select":
        ops = doc.get("options")
        if isinstance(ops, list) and (not ops or not all(isinstance(x, str) for x in ops)):
            problems.append("options: a non-empty list of strings")
    if component == "number":
        lo, hi, step = doc.get("min", 1.0), doc.get("max", 100.0), doc.get("step", 1.0)
        if _is(lo, NUM) and _is(hi, NUM) and lo >= hi:
            problems.append("max: must be greater than min")
        if _is(step, NUM) and step < 1e-3:
            problems.append("step: at least 0.001")
    if component == "switch" and doc.get("device_class") not in (None, *SWITCH_CLASSES):
        problems.append(f"device_class: not one of {SWITCH_CLASSES}")
    return problems
