"""Temperature sources: a DS18B20 on 1-Wire (w1thermsensor), a BME280 on I2C (smbus2 and the
RPi.bme280 driver), a file a feed keeps fresh, a fixed value, or none.

Every source's :meth:`read` returns degrees Celsius or raises :class:`SensorError` with a reason
(``missing``: no device or no file; ``not_ready``: the device answered but had no reading (CRC
failure, power-on reset value 85 °C); ``garbage``: not a number). Whether a *number* can be
trusted (range, stuck, age) is judged above, by :class:`edge_agent.io.safety.SensorSupervisor`.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from tclbase.schema.io import IndoorTable, OutdoorTable

# w1thermsensor modprobes the w1 modules when imported, which needs root; on a Pi the
# dtoverlay=w1-gpio line of config.txt (deploy/README.md) loads them at boot instead
os.environ.setdefault("W1THERMSENSOR_NO_KERNEL_MODULE", "1")


class SensorError(Exception):
    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason, self.detail = reason, detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class W1Sensor:
    """A DS18B20 read through w1thermsensor from ``w1_dir`` (its class attribute ``BASE_DIRECTORY``
    points at the folder, so a test's fake sysfs tree is read by the library's own code)."""

    def __init__(self, cfg: IndoorTable) -> None:
        try:
            import w1thermsensor
        except ImportError as e:
            raise SensorError("missing", f"io.indoor: w1thermsensor is not installed ({e}); "
                                         "pip install 'tclfleet[device]'") from None
        self._w1 = w1thermsensor
        self.cls = type("W1ThermSensorAt", (w1thermsensor.W1ThermSensor,), {"BASE_DIRECTORY": Path(cfg.w1_dir)})
        self.sensor_id = cfg.sensor_id
        self.dev = None
        self.name = f"ds18b20 {cfg.sensor_id or '(first)'} in {cfg.w1_dir}"

    def _open(self):
        w1 = self._w1
        try:
            if self.sensor_id is None:
                return self.cls(sensor_type=w1.Sensor.DS18B20)
            return self.cls(sensor_type=w1.Sensor.DS18B20, sensor_id=self.sensor_id)
        except (w1.NoSensorFoundError, OSError) as e:
            raise SensorError("missing", str(e)) from None

    def read(self) -> float:
        w1 = self._w1
        if self.dev is None:
            self.dev = self._open()
        try:
            return float(self.dev.get_temperature())
        except w1.NoSensorFoundError as e:
            self.dev = None           # pulled: look for it again next time
            raise SensorError("missing", str(e)) from None
        except (w1.SensorNotReadyError, w1.ResetValueError) as e:
            raise SensorError("not_ready", str(e)) from None
        except (ValueError, IndexError) as e:   # a w1_slave file that is not the driver's format
            raise SensorError("garbage", str(e)) from None
        except OSError as e:
            self.dev = None
            raise SensorError("missing", str(e)) from None


class Bme280Sensor:
    """A BME280 on ``/dev/i2c-<bus>`` at ``address`` (smbus2 and the RPi.bme280 driver).
    ``bus_factory(bus_no)`` opens the bus (default ``smbus2.SMBus``; a test passes a register map)."""

    def __init__(self, cfg: IndoorTable, bus_factory=None) -> None:
        try:
            import bme280
            import smbus2
        except ImportError as e:
            raise SensorError("missing", f"io.indoor: smbus2 / RPi.bme280 not installed ({e}); "
                                         "pip install 'tclfleet[device]'") from None
        self._bme, self._open = bme280, bus_factory or smbus2.SMBus
        self.bus_no, self.address = cfg.i2c_bus, cfg.i2c_address
        self.bus = None
        self.cal = None
        self.name = f"bme280 at /dev/i2c-{cfg.i2c_bus} 0x{cfg.i2c_address:02x}"

    def read(self) -> float:
        try:
            if self.bus is None:
                self.bus = self._open(self.bus_no)
                self.cal = self._bme.load_calibration_params(self.bus, self.address)
            return float(self._bme.sample(self.bus, self.address, self.cal).temperature)
        except OSError as e:          # no bus, no device at the address (EREMOTEIO), unplugged
            self._close()
            raise SensorError("missing", f"{self.name}: {e}") from None

    def _close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.close()
            except OSError:
                pass
        self.bus = self.cal = None


class FileSensor:
    """A temperature a feed writes as text into ``path`` (°C); its age is the file's mtime."""

    def __init__(self, path: str) -> None:
        self.path = Path(path)
        self.name = f"file {path}"

    def read_with_age(self) -> tuple[float, float]:
        """The value and the wall time the file was last written."""
        try:
            st = self.path.stat()
            text = self.path.read_text(errors="replace").strip()
        except OSError as e:
            raise SensorError("missing", f"{self.path}: {e.strerror or e}") from None
        try:
            v = float(text.split()[0]) if text else float("nan")
        except ValueError:
            raise SensorError("garbage", f"{self.path}: {text[:40]!r} is not a number") from None
        if not math.isfinite(v):
            raise SensorError("garbage", f"{self.path}: {text[:40]!r} is not a finite number")
        return v, st.st_mtime

    def read(self) -> float:
        return self.read_with_age()[0]


def make_indoor(cfg: IndoorTable):
    """The indoor source ``[io.indoor]`` names (``None`` for ``model``: no sensor)."""
    if cfg.kind == "ds18b20":
        return W1Sensor(cfg)
    if cfg.kind == "bme280":
        return Bme280Sensor(cfg)
    if cfg.kind == "file":
        return FileSensor(cfg.path)
    return None


class Outdoor:
    """The ambient temperature of ``[io.outdoor]``: :meth:`value` is the ambient (°C) or ``None``
    (use ``[tcl] Ta``); a feed file older than ``max_age_s`` is ignored (``stale``)."""

    def __init__(self, cfg: OutdoorTable) -> None:
        self.cfg = cfg
        self.file = FileSensor(cfg.path) if cfg.kind == "file" else None
        self.last_error: str | None = None

    def value(self, now: float | None = None) -> float | None:
        self.last_error = None
        if self.cfg.kind == "fixed":
            return self.cfg.value
        if self.file is None:
            return None
        try:
            v, mtime = self.file.read_with_age()
        except SensorError as e:
            self.last_error = e.reason
            return None
        if (time.time() if now is None else now) - mtime > self.cfg.max_age_s:
            self.last_error = "stale"
            return None
        if not -100.0 <= v <= 200.0:
            self.last_error = "garbage"
            return None
        return v
