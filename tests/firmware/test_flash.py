"""``tclfleet flash`` without a board: detection, the clear no-board error (exit code 2), and
the upload command it would run."""

from __future__ import annotations

import subprocess
import sys

import pytest
from serial.tools.list_ports_common import ListPortInfo

from tclfleet.firmware import flash


def port(device, vid=None, pid=None):
    p = ListPortInfo(device, skip_link_detection=True)
    p.vid, p.pid = vid, pid
    return p


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "tclfleet.cli", *args], capture_output=True, text=True, timeout=120)


def test_detects_uno_and_clones_only():
    ports = [port("/dev/ttyS0"), port("/dev/ttyACM0", 0x2341, 0x0043), port("/dev/ttyUSB0", 0x1A86, 0x7523),
             port("/dev/ttyUSB1", 0x046D, 0xC52B)]
    assert [p.device for p in flash.detect_boards(ports)] == ["/dev/ttyACM0", "/dev/ttyUSB0"]
    assert flash.choose_port(None, ports[:2]) == "/dev/ttyACM0"
    with pytest.raises(flash.NoBoard, match="several boards"):
        flash.choose_port(None, ports)
    with pytest.raises(flash.NoBoard, match="no board attached.*ttyS0"):
        flash.choose_port(None, ports[:1])


def test_no_board_at_port_exits_2():
    r = run_cli("flash", "--serial-port", "/dev/tclfleet-no-such-board")
    assert r.returncode == 2
    assert "no board at /dev/tclfleet-no-such-board" in r.stderr


def test_autodetect_without_board_exits_2():
    if flash.detect_boards():
        pytest.skip("a board is attached to this machine")
    r = run_cli("flash")
    assert r.returncode == 2
    assert "no board attached" in r.stderr
    r = run_cli("flash", "--list")
    assert r.returncode == 2


def test_dry_run_commands(tmp_path, toolchain):
    dev = tmp_path / "ttyACM9"
    dev.touch()
    r = run_cli("flash", "--serial-port", str(dev), "--dry-run")
    assert r.returncode == 0, r.stderr
    assert "run -d" in r.stderr and "-e uno -t upload --upload-port " + str(dev) in r.stderr
    r = run_cli("flash", "--serial-port", str(dev), "--dry-run", "--avrdude")
    assert r.returncode == 0, r.stderr
    assert f"avrdude -p atmega328p -c arduino -P {dev}" in r.stderr and "firmware.hex:i" in r.stderr
