"""Edge agent: one smart thermostat — the law, and (later) its Zenoh networking."""
