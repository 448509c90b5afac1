"""``tclfleet flash``: upload the firmware to an Arduino Uno.

Wraps ``pio run -e uno -t upload`` (PlatformIO, the user path with network) or, with
``--avrdude``, the offline build (firmware/Makefile) uploaded by ``avrdude -c arduino``.
The port is auto-detected with pyserial's ``list_ports`` (USB VID of Arduino boards and of the
USB-serial chips of common clones). No board attached → a clear message and exit code 2.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

from serial.tools import list_ports

from .build import firmware_sources

# USB vendor IDs: Arduino LLC / Arduino SRL, and the USB-serial chips of Uno clones
BOARD_VIDS = {0x2341: "Arduino", 0x2A03: "Arduino", 0x1A86: "CH340", 0x0403: "FTDI", 0x10C4: "CP210x"}


class FlashError(Exception):
    """Flashing cannot start (exit code 2)."""


class NoBoard(FlashError):
    """No board attached (or not at the given port)."""


def detect_boards(ports=None) -> list:
    """Serial ports that look like an Uno (``ports`` defaults to ``list_ports.comports()``)."""
    ports = list_ports.comports() if ports is None else ports
    return [p for p in ports if p.vid in BOARD_VIDS]


def choose_port(port: str | None, ports=None) -> str:
    if port:
        if not os.path.exists(port):
            raise NoBoard(f"no board at {port}: no such device")
        return port
    boards = detect_boards(ports)
    if not boards:
        seen = ", ".join(p.device for p in (list_ports.comports() if ports is None else ports)) or "none"
        raise NoBoard("no board attached: no USB serial port of an Arduino Uno (or clone) found "
                      f"(serial ports seen: {seen}). Plug the board in, or give --port.")
    if len(boards) > 1:
        raise NoBoard("several boards attached: " + ", ".join(f"{p.device} ({BOARD_VIDS[p.vid]})" for p in boards)
                      + "; choose one with --serial-port")
    return boards[0].device


def upload_command(port: str, env: str = "uno", avrdude: bool = False, hex_path: str | None = None) -> list[str]:
    if avrdude:
        return ["avrdude", "-p", "atmega328p", "-c", "arduino", "-P", port, "-b", "115200", "-D",
                "-U", f"flash:w:{hex_path}:i"]
    pio = shutil.which("pio") or shutil.which("platformio")
    return [pio or "pio", "run", "-d", str(firmware_sources()), "-e", env, "-t", "upload", "--upload-port", port]


def flash(port: str | None = None, env: str = "uno", avrdude: bool = False, dry_run: bool = False) -> int:
    """Returns the upload's exit code; raises NoBoard (exit 2) when no board is attached, FlashError when no uploader."""
    dev = choose_port(port)
    hex_path = None
    if avrdude:
        from .build import build_firmware
        hex_path = str(build_firmware().with_suffix(".hex"))
        if not shutil.which("avrdude") and not dry_run:
            raise FlashError("avrdude is not installed (apt-get install avrdude)")
    elif not (shutil.which("pio") or shutil.which("platformio")) and not dry_run:
        raise FlashError("PlatformIO is not installed: pip install '.[firmware]' in a tclfleet checkout, or use --avrdude")
    cmd = upload_command(dev, env, avrdude, hex_path)
    print(("would run: " if dry_run else "running: ") + " ".join(cmd), file=sys.stderr)
    if dry_run:
        return 0
    from .pio import pio_env
    return subprocess.run(cmd, env=pio_env()).returncode
