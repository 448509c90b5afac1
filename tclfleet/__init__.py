"""tclfleet: demand response with thermostatically controlled loads — an edge fleet emulator."""
__version__ = "0.1.0"
