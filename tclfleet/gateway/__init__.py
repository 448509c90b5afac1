"""Gateways between a tclfleet fleet and other systems: :mod:`.mqtt` (Home Assistant over MQTT)."""
