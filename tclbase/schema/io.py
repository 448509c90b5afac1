"""The ``[io]`` table of an agent's TOML file: what the agent switches and what it measures
(``edge_agent.io`` drives it).

``backend = "emulated"`` (the default) is the agent as it always was: the thermal model is the
TCL. ``backend = "device"`` runs a real thermostat: a relay or contactor on a GPIO pin
(gpiozero), the indoor temperature from a DS18B20 (w1thermsensor), a BME280 (smbus2) or a file,
the outdoor temperature from a file or a fixed value. The law then runs on the measured
temperature and the thermal model is the agent's estimator (re-anchored to each good reading).

Durations of ``[io.safety]`` are **device seconds**: wall seconds times ``[clock] speedup``
(on a device, speedup is 1 and they are wall seconds; the closed-loop tests speed a room up).
"""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta, Struct, field

from .core import invalid
from .types import Celsius

Path_ = Annotated[str, Meta(min_length=1, max_length=4096, description="path, relative to the file's folder")]
DevS = Annotated[float, Meta(gt=0.0, le=1e7, description="device s")]
# a DS18B20's id as its sysfs folder names it after the family code: 28-<12 hex digits>
W1_ID = r"\A[0-9a-fA-F]{12}\Z"


class _Table(Struct, forbid_unknown_fields=True, frozen=True):
    pass


class RelayTable(_Table):
    """``[io.relay]``: the output switching the compressor (a relay board or a contactor's coil)."""

    kind: Annotated[Literal["gpio", "none"], Meta(description=(
        "gpio: a gpiozero OutputDevice; none: no output (measure only, the law still runs)"))] = "gpio"
    pin: Annotated[int, Meta(ge=0, le=63, description="BCM GPIO number")] = 17
    active_high: Annotated[bool, Meta(description=(
        "true: the pin high energises the relay; false for the usual active-low relay boards"))] = True
    pin_factory: Annotated[Literal["auto", "lgpio", "rpigpio", "pigpio", "native", "mock"], Meta(description=(
        "gpiozero pin factory (auto: gpiozero's choice or GPIOZERO_PIN_FACTORY; mock: gpiozero's "
        "MockFactory, for tests and demos without a board)"))] = "auto"


class IndoorTable(_Table):
    """``[io.indoor]``: the indoor temperature the law runs on."""

    kind: Annotated[Literal["ds18b20", "bme280", "file", "model"], Meta(description=(
        "ds18b20 (1-Wire, w1thermsensor), bme280 (I2C, smbus2), file (a number in °C), model "
        "(no sensor: the thermal model's temperature)"))] = "ds18b20"
    sensor_id: Annotated[str, Meta(pattern=W1_ID, description=(
        "ds18b20: the 12 hex digits after '28-' in /sys/bus/w1/devices (absent: the only sensor)"))] | None = None
    w1_dir: Annotated[Path_, Meta(description="ds18b20: the 1-Wire devices folder")] = "/sys/bus/w1/devices"
    i2c_bus: Annotated[int, Meta(ge=0, le=255, description="bme280: /dev/i2c-N")] = 1
    i2c_address: Annotated[int, Meta(ge=0x03, le=0x77, description="bme280: 0x76 or 0x77")] = 0x76
    path: Annotated[Path_, Meta(description="file: holds the temperature, °C, as text")] | None = None

    def __post_init__(self) -> None:
        if self.kind == "file" and self.path is None:
            raise invalid("schema", "path", "indoor.kind = 'file' needs the file's path")


class OutdoorTable(_Table):
    """``[io.outdoor]``: the ambient temperature of the thermal model (``[tcl] Ta`` when ``none``)."""

    kind: Annotated[Literal["none", "fixed", "file"], Meta(description=(
        "none: [tcl] Ta; fixed: value; file: a number in °C a feed keeps fresh"))] = "none"
    value: Annotated[Celsius, Meta(description="fixed: the ambient, °C")] | None = None
    path: Annotated[Path_, Meta(description="file: holds the ambient, °C, as text")] | None = None
    max_age_s: Annotated[float, Meta(gt=0.0, le=1e7, description=(
        "file: a file not rewritten for this long (wall s) is ignored and [tcl] Ta used (counted)"))] = 3600.0

    def __post_init__(self) -> None:
        if self.kind == "fixed" and self.value is None:
            raise invalid("schema", "value", "outdoor.kind = 'fixed' needs value")
        if self.kind == "file" and self.path is None:
            raise invalid("schema", "path", "outdoor.kind = 'file' needs the file's path")


class SafetyTable(_Table):
    """``[io.safety]``: what the driver enforces below the law, whatever the law asks (each held
    switch and each fault counted in the agent's telemetry counters)."""

    min_on_s: Annotated[float, Meta(ge=0.0, le=1e7, description=(
        "the relay never leaves ON sooner, device s"))] | Literal["law"] = "law"
    min_off_s: Annotated[float, Meta(ge=0.0, le=1e7, description=(
        "the relay never restarts sooner, device s"))] | Literal["law"] = "law"
    max_cycles_per_hour: Annotated[float, Meta(ge=0.0, le=3.6e6, description=(
        "starts allowed in any device hour (0: no limit)"))] | Literal["auto"] = "auto"
    t_min: Annotated[Celsius, Meta(description="a reading below this is garbage, °C")] = -30.0
    t_max: Annotated[Celsius, Meta(description="a reading above this is garbage, °C")] = 70.0
    max_age_s: Annotated[DevS, Meta(description=(
        "no good reading for this long: the sensor is faulty (the local thermostat on the estimate "
        "from the last good reading takes over)"))] = 30.0
    stuck_s: Annotated[DevS, Meta(description=(
        "a reading unchanged for this long while the relay ran (or 3 times this long at all) is stuck"))] = 900.0
    fault_timeout_s: Annotated[DevS, Meta(description="faulty this long: relay OFF until the sensor recovers")] = 600.0
    recover_readings: Annotated[int, Meta(ge=1, le=1000, description="good readings in a row that end a fault")] = 3
    poll_s: Annotated[float, Meta(gt=0.0, le=3600.0, description="sensor read period, wall s")] = 1.0
    stall_s: Annotated[DevS, Meta(description=(
        "the law asked nothing for this long (stalled, crashed): the driver's own thermostat runs"))] = 60.0

    def __post_init__(self) -> None:
        if not self.t_min < self.t_max:
            raise invalid("range", "t_max", f"must exceed t_min ({self.t_max:g} <= {self.t_min:g})")


class WatchdogTable(_Table):
    """``[io.watchdog]``: a hardware watchdog kicked while the driver runs; a hung or killed agent
    stops kicking and the board resets (a clean exit disarms it with the magic close 'V')."""

    enabled: Annotated[bool, Meta(description="kick the watchdog device")] = False
    path: Annotated[Path_, Meta(description="the watchdog device")] = "/dev/watchdog"
    period_s: Annotated[float, Meta(gt=0.0, le=60.0, description="kick period, wall s (below the device's timeout)")] = 5.0


class IoTable(_Table):
    """``[io]``: the agent's inputs and outputs (``edge_agent.io``; docs/thermostat.md)."""

    backend: Annotated[Literal["emulated", "device"], Meta(description=(
        "emulated: the thermal model is the TCL; device: a relay and sensors (the model estimates)"))] = "emulated"
    relay: RelayTable = field(default_factory=RelayTable)
    indoor: IndoorTable = field(default_factory=IndoorTable)
    outdoor: OutdoorTable = field(default_factory=OutdoorTable)
    safety: SafetyTable = field(default_factory=SafetyTable)
    watchdog: WatchdogTable = field(default_factory=WatchdogTable)
    max_clock_offset_s: Annotated[float, Meta(ge=0.0, le=1e6, description=(
        "a clock offset from the coordinator's signed timestamps beyond this: no phase lock, the "
        "local thermostat (counted clock_unsynced_ticks); 0: never judged; absent: 1 s with "
        "backend = device, 0 emulated"))] | None = None

    @property
    def device(self) -> bool:
        return self.backend == "device"

    @property
    def clock_bound_s(self) -> float:
        """The clock offset bound in force (0: not judged)."""
        if self.max_clock_offset_s is not None:
            return self.max_clock_offset_s
        return 1.0 if self.device else 0.0
