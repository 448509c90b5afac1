"""tclfleet: demand response with thermostatically controlled loads — an edge fleet emulator."""
from tclbase import __version__  # noqa: F401  (one version, declared in the base package)
