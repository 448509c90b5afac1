"""The relay output: a gpiozero ``OutputDevice`` on a GPIO pin (or no output at all).

gpiozero picks the pin library itself (lgpio on a Pi 5 / Bookworm, RPi.GPIO, pigpio) unless
``[io.relay] pin_factory`` names one; ``mock`` is gpiozero's ``MockFactory`` (tests and demos
without a board). The relay is created **de-energised** (``initial_value=False``), and
:meth:`GpioRelay.off` is what every exit path calls (``edge_agent.io.safety.ExitGuard``).

Wiring (docs/thermostat.md): the relay's normally-open contact closes the compressor
contactor's coil circuit in **series with the unit's own thermostat**, so a de-energised relay
(agent stopped, crashed, board unpowered, pin released) means compressor OFF, and the unit's own
thermostat and its high-pressure cut-out keep their authority whatever the agent does.
"""

from __future__ import annotations

import threading

from tclbase.schema.io import RelayTable

_MOCK = None
_MOCK_LOCK = threading.Lock()


def mock_factory():
    """The process's one gpiozero ``MockFactory`` (tests, demos): the emulated rooms of
    :mod:`edge_agent.io.bench` read the same pins the relays drive."""
    global _MOCK
    from gpiozero import Device
    from gpiozero.pins.mock import MockFactory

    with _MOCK_LOCK:
        if isinstance(Device.pin_factory, MockFactory):
            return Device.pin_factory
        if _MOCK is None:
            _MOCK = MockFactory()
        return _MOCK


def pin_factory(name: str):
    """The gpiozero pin factory ``[io.relay] pin_factory`` names (``None``: gpiozero's default)."""
    if name == "auto":
        return None
    if name == "mock":
        return mock_factory()
    import importlib
    mod, cls = {"lgpio": ("gpiozero.pins.lgpio", "LGPIOFactory"), "rpigpio": ("gpiozero.pins.rpigpio", "RPiGPIOFactory"),
                "pigpio": ("gpiozero.pins.pigpio", "PiGPIOFactory"), "native": ("gpiozero.pins.native", "NativeFactory")}[name]
    return getattr(importlib.import_module(mod), cls)()


class RelayError(RuntimeError):
    """The relay output cannot be opened (no GPIO, pin busy, library missing): names the field."""


class GpioRelay:
    """A relay (or a contactor's coil driver) on BCM pin ``cfg.pin``."""

    def __init__(self, cfg: RelayTable) -> None:
        try:
            from gpiozero import OutputDevice
        except ImportError as e:   # the [device] extra is not installed
            raise RelayError(f"io.relay: gpiozero is not installed ({e}); pip install 'tclfleet[device]'") from None
        try:
            self.dev = OutputDevice(cfg.pin, active_high=cfg.active_high, initial_value=False,
                                    pin_factory=pin_factory(cfg.pin_factory))
        except Exception as e:     # gpiozero raises its own errors (BadPinFactory, GPIOPinInUse, ...)
            raise RelayError(f"io.relay.pin {cfg.pin} (pin_factory {cfg.pin_factory}): {type(e).__name__}: {e}") from None
        self.pin = cfg.pin
        self._lock = threading.Lock()
        self.closed = False

    @property
    def value(self) -> int:
        """1 while the relay is energised."""
        return int(bool(self.dev.value)) if not self.closed else 0

    def set(self, on: bool) -> None:
        with self._lock:
            if self.closed:
                return
            if on:
                self.dev.on()
            else:
                self.dev.off()

    def off(self) -> None:
        """De-energise (any thread, a signal handler too)."""
        try:
            self.dev.off()
        except Exception:   # noqa: BLE001 - an exit path: never raise
            pass

    def close(self) -> None:
        """De-energise, then release the pin."""
        with self._lock:
            if self.closed:
                return
            self.off()
            self.closed = True
            try:
                self.dev.close()
            except Exception:   # noqa: BLE001
                pass


class NullRelay:
    """No output (``[io.relay] kind = "none"``): the agent measures and reports only."""

    pin = None
    closed = False

    def __init__(self, cfg: RelayTable | None = None) -> None:
        self._v = 0

    @property
    def value(self) -> int:
        return self._v

    def set(self, on: bool) -> None:
        self._v = int(bool(on))

    def off(self) -> None:
        self._v = 0

    def close(self) -> None:
        self._v = 0
        self.closed = True


def make_relay(cfg: RelayTable):
    return GpioRelay(cfg) if cfg.kind == "gpio" else NullRelay(cfg)
