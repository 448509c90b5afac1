"""A real thermostat's share of a deployment: ``tclfleet deploy init --io SPEC`` puts the agents'
``[io]`` table (:mod:`tclbase.schema.io`) in the bundle (``io.toml``); ``install --role agent``
writes it into the agent's TOML file and adds what the device needs — udev rules giving the
service's groups the GPIO chip, the I2C bus and the watchdog, a unit drop-in with those groups,
and ``setup-io.sh`` (groups, ``config.txt`` overlays for 1-Wire, I2C and the watchdog); ``install
--role bridge`` adds the udev rule of the Uno and the common USB-serial clones.

``SPEC`` is ``emulated`` or comma-separated ``KEY=VALUE``::

    relay=gpio:PIN | none          indoor=ds18b20[:ID] | bme280[:ADDR[:BUS]] | file:PATH | model
    active_high=true | false       outdoor=none | fixed:CELSIUS | file:PATH
    pin_factory=auto | lgpio | rpigpio | pigpio | native | mock
    watchdog=on | off              max_clock_offset_s=S
"""

from __future__ import annotations

from typing import Any

import msgspec

from tclbase.errors import UsageError
from tclbase.schema import SchemaError, convert
from tclbase.schema.io import IoTable

BUNDLE_FILE = "io.toml"
UDEV_FILE = "60-tclfleet.rules"
KEYS = ("relay", "active_high", "pin_factory", "indoor", "outdoor", "watchdog", "max_clock_offset_s")

# USB ids of the Arduino Uno (genuine: its 16U2) and of the USB-serial chips of its common clones
SERIAL_IDS = (("2341", "0043", "Arduino Uno"), ("2341", "0001", "Arduino Uno (early)"), ("2a03", "0043", "Arduino.org Uno"),
              ("1a86", "7523", "CH340 clone"), ("0403", "6001", "FTDI FT232R"), ("10c4", "ea60", "Silicon Labs CP210x"))


def _bad(key: str, msg: str) -> UsageError:
    return UsageError(f"--io {key}: {msg}")


def parse_spec(spec: str) -> dict[str, Any]:
    """The ``[io]`` table ``SPEC`` stands for, checked against :class:`IoTable` (exit 2 naming the key)."""
    spec = spec.strip()
    if spec == "emulated":
        return {"backend": "emulated"}
    io: dict[str, Any] = {"backend": "device", "relay": {}, "indoor": {}}
    for item in filter(None, (x.strip() for x in spec.split(","))):
        key, eq, val = item.partition("=")
        if not eq or key not in KEYS:
            raise _bad(item, f"expected KEY=VALUE with KEY one of {', '.join(KEYS)} (or the whole spec 'emulated')")
        kind, _, arg = val.partition(":")
        try:
            if key == "relay":
                io["relay"].update({"kind": "none"} if val == "none" else {"kind": kind, "pin": int(arg)})
            elif key in ("active_high", "pin_factory"):
                io["relay"][key] = {"true": True, "false": False}.get(val, val) if key == "active_high" else val
            elif key == "indoor":
                io["indoor"]["kind"] = kind
                if kind == "ds18b20" and arg:
                    io["indoor"]["sensor_id"] = arg.removeprefix("28-")
                elif kind == "bme280" and arg:
                    addr, _, bus = arg.partition(":")
                    io["indoor"]["i2c_address"] = int(addr, 0)
                    if bus:
                        io["indoor"]["i2c_bus"] = int(bus)
                elif kind == "file":
                    io["indoor"]["path"] = arg
            elif key == "outdoor":
                io["outdoor"] = {"kind": kind, **({"value": float(arg)} if kind == "fixed" else
                                                  {"path": arg} if kind == "file" else {})}
            elif key == "watchdog":
                if val not in ("on", "off"):
                    raise ValueError("use on or off")
                io["watchdog"] = {"enabled": val == "on"}
            else:
                io[key] = float(val)
        except ValueError as e:
            raise _bad(item, str(e)) from None
    try:
        convert(io, IoTable, "--io")
    except SchemaError as e:
        raise UsageError(str(e)) from None
    return io


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def to_toml(io: dict[str, Any]) -> str:
    """The ``[io]`` table as TOML text (its sub-tables ``[io.relay]``, ...)."""
    out = ["[io]"] + [f"{k} = {_value(v)}" for k, v in io.items() if not isinstance(v, dict)]
    for name, sub in io.items():
        if isinstance(sub, dict) and sub:
            out += ["", f"[io.{name}]"] + [f"{k} = {_value(v)}" for k, v in sub.items()]
    return "\n".join(out) + "\n"


def table(io: dict[str, Any]) -> IoTable:
    return msgspec.convert(io, IoTable)


def udev_rules(io: IoTable | None, serial: bool, group: str = "tclfleet") -> str:
    """udev rules: the GPIO chip, I2C and the watchdog for a device agent; the Uno and its clones'
    USB-serial chips (``dialout``, and a stable ``/dev/tclfleet-uno-*`` link) for a bridge."""
    lines = ["# tclfleet (tclfleet deploy install): device access for the services' group, nothing more"]
    if io is not None and io.device:
        lines += ['# the relay: gpiozero opens /dev/gpiochip* (lgpio); Raspberry Pi OS already has these for "gpio"',
                  'SUBSYSTEM=="gpio", KERNEL=="gpiochip*", GROUP="gpio", MODE="0660"',
                  'KERNEL=="gpiomem", GROUP="gpio", MODE="0660"']
        if io.indoor.kind == "bme280":
            lines += ["# the BME280 on I2C", 'SUBSYSTEM=="i2c-dev", GROUP="i2c", MODE="0660"']
        if io.watchdog.enabled:
            lines += ["# the hardware watchdog the agent kicks ([io.watchdog]); only its service may open it",
                      f'KERNEL=="watchdog", GROUP="{group}", MODE="0660"']
        lines += ["# a DS18B20's /sys/bus/w1/devices/28-*/w1_slave is world-readable: no rule needed"]
    if serial:
        lines += ["# the bridge's Uno: the genuine board and the USB-serial chips of its common clones"]
        for vid, pid, what in SERIAL_IDS:
            lines.append(f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{vid}", ATTRS{{idProduct}}=="{pid}", GROUP="dialout", '
                         f'MODE="0660", SYMLINK+="tclfleet-uno-%n"   # {what}')
    return "\n".join(lines) + "\n"


def groups(io: IoTable) -> list[str]:
    """The supplementary groups the agent's service needs for ``io``."""
    g = ["gpio"] if io.device and io.relay.kind == "gpio" else []
    if io.device and io.indoor.kind == "bme280":
        g.append("i2c")
    return g


def dropin(io: IoTable) -> str:
    """The agent instance's unit drop-in: its device groups."""
    g = groups(io)
    text = "# written by tclfleet deploy install: this agent's devices ([io], docs/thermostat.md)\n[Service]\n"
    return text + (f"SupplementaryGroups={' '.join(g)}\n" if g else "")


def setup_script(io: IoTable, user: str = "tclfleet") -> str:
    """``setup-io.sh``: groups and the boot overlays a Pi needs for ``io`` (run once, as root, then reboot)."""
    pin = "4"
    lines = ["#!/bin/sh", "# written by tclfleet deploy install: run once as root on the device, then reboot",
             "set -eu", 'CFG=/boot/firmware/config.txt; [ -f "$CFG" ] || CFG=/boot/config.txt',
             "line() { grep -qxF \"$1\" \"$CFG\" || echo \"$1\" >> \"$CFG\"; }"]
    for g in groups(io):
        lines += [f"getent group {g} >/dev/null || groupadd --system {g}", f"usermod -aG {g} {user}"]
    if io.indoor.kind == "ds18b20":
        lines += [f"line dtoverlay=w1-gpio,gpiopin={pin}    # DS18B20 data on GPIO{pin} (4.7 kΩ pull-up to 3V3)"]
    if io.indoor.kind == "bme280":
        lines += ["line dtparam=i2c_arm=on"]
    if io.watchdog.enabled:
        lines += ["line dtparam=watchdog=on", f"getent group {user} >/dev/null || groupadd --system {user}"]
    lines += ["udevadm control --reload-rules && udevadm trigger", 'echo "done: reboot to load the overlays"']
    return "\n".join(lines) + "\n"
