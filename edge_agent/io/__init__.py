"""The agent's inputs and outputs (``[io]`` of its TOML file, :mod:`tclbase.schema.io`).

``backend = "emulated"``: the thermal model is the TCL (every fleet, test and demo so far).
``backend = "device"``: a real thermostat —

* :mod:`.relay` — the compressor's relay through gpiozero (``OutputDevice``);
* :mod:`.sensors` — the indoor temperature (DS18B20 via w1thermsensor, BME280 via smbus2, a
  file), the outdoor one (a file a feed keeps fresh, a fixed value);
* :mod:`.safety` — below the law: minimum ON/OFF and starts per hour at the relay, sensor faults
  to the local thermostat then OFF, relay OFF at exit and on SIGTERM, a hardware watchdog;
* :mod:`.driver` — the driver thread and :class:`~.driver.IoLaw`, the agent's law on a device;
* :mod:`.timesync` — the clock offset from the coordinator's signed timestamps;
* :mod:`.bench` — an emulated room on gpiozero's mock pins and a fake 1-Wire tree (tests, demos).

docs/thermostat.md is the walkthrough (wiring included).
"""

from __future__ import annotations

from collections.abc import Callable


def make_io_law(cfg, runner, count: Callable, counters: dict, wall_at: Callable, speedup: Callable):
    """The :class:`~.driver.IoLaw` of an agent whose ``cfg.io.backend`` is ``"device"``, wrapping
    ``runner`` (its :class:`edge_agent.lawpath.LawRunner`, the estimator)."""
    from .driver import IoLaw, relay_limits

    lo, hi = cfg.Ts - cfg.delta / 2, cfg.Ts + cfg.delta / 2
    return IoLaw(runner, cfg.io, (lo, hi), relay_limits(cfg.io, cfg.law, cfg.f), wall_at, speedup, counters,
                 name=cfg.id)
