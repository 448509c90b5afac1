"""The firmware side of tclfleet: build wrapper for the Arduino Uno firmware (``firmware/``),
the simavr emulator runner, the serial protocol codec, ``tclfleet flash`` and the golden-vector
drivers that pin the C++ core to the Python law."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
FIRMWARE_DIR = REPO_ROOT / "firmware"
GOLDEN_DIR = REPO_ROOT / "tests" / "golden"
