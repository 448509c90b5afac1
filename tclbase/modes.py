"""The operating modes of an agent — one definition for commands, telemetry, the store and scenarios.

* ``free``: the natural oscillator (own frequency, no lock);
* ``sync``: eq. (11) at the consensus frequency with α = 0;
* ``desync``: eq. (11) with the commanded α and slot;
* ``regulate``: ``desync`` plus the duty channel following the signed regulation signal
  (:mod:`edge_agent.law.regulation`);
* ``thermostat``: the local hysteresis thermostat of eq. (1) (the fallback when commands expire).
"""

MODES = ("free", "sync", "desync", "regulate", "thermostat")
