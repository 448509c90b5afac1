"""The relay at exit, through the real ``tclfleet agent`` process: a device agent on gpiozero's
MockFactory (its pins log every level they take to a file) whose room is hot, so its relay is ON;
SIGTERM turns the relay OFF before the agent leaves and disarms the watchdog (magic close 'V');
SIGKILL leaves the pin as it was — what the wiring (normally-open contact in series with the
unit's thermostat, the board's pull resistor) and the hardware watchdog, no longer kicked, are
for (docs/thermostat.md)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow   # two agent processes, ~11 s each

WRAPPER = textwrap.dedent('''
    import os, sys
    from gpiozero import Device
    from gpiozero.pins.mock import MockFactory, MockPin
    log = sys.argv[1]

    class LoggedPin(MockPin):
        """A mock pin that appends each level it is driven to to a file (read by the test)."""
        def _change_state(self, value):
            changed = super()._change_state(value)
            with open(log, "a") as f:
                f.write(f"{int(value)}\\n")
            return changed

    Device.pin_factory = MockFactory(pin_class=LoggedPin)
    from edge_agent.config import AgentConfig
    from edge_agent.io.bench import Bench, Room
    c = AgentConfig(id="x")
    room = Room(sys.argv[2], "000000000017", 17, c.P, c.R, c.C, c.Ta, T0=31.0, factory=Device.pin_factory)
    Bench([room]).start()
    from tclfleet.cli import main
    sys.exit(main(["agent", "-c", sys.argv[3]]))
''')


def _start(tmp_path: Path, router: str) -> tuple[subprocess.Popen, Path, Path]:
    w1, log, wd = tmp_path / "w1", tmp_path / "pin17.log", tmp_path / "watchdog"
    toml = tmp_path / "agent.toml"
    toml.write_text(textwrap.dedent(f'''
        [agent]
        id = "x1"
        fleet = "ioexit"
        [zenoh]
        mode = "client"
        connect = ["{router}"]
        [io]
        backend = "device"
        [io.relay]
        pin = 17
        [io.indoor]
        kind = "ds18b20"
        w1_dir = "{w1}"
        [io.safety]
        poll_s = 0.1
        [io.watchdog]
        enabled = true
        path = "{wd}"
        period_s = 0.1
    '''))
    (tmp_path / "wrap.py").write_text(WRAPPER)
    p = subprocess.Popen([sys.executable, str(tmp_path / "wrap.py"), str(log), str(w1), str(toml)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 30
    while time.monotonic() < end and not (log.exists() and log.read_text().split()[-1:] == ["1"]):
        assert p.poll() is None, p.communicate()
        time.sleep(0.1)
    assert log.read_text().split()[-1] == "1", "the hot room's relay should be ON"
    time.sleep(0.5)
    return p, log, wd


@pytest.mark.timeout(60)
def test_sigterm_turns_the_relay_off_and_disarms_the_watchdog(tmp_path, router):
    p, log, wd = _start(tmp_path, router)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err[-2000:]
    assert log.read_text().split()[-1] == "0", log.read_text()
    data = wd.read_bytes()
    assert len(data) > 3 and data.endswith(b"V") and set(data[:-1]) == {0}


@pytest.mark.timeout(60)
def test_sigkill_leaves_the_pin_to_the_wiring_and_the_watchdog(tmp_path, router):
    p, log, wd = _start(tmp_path, router)
    os.kill(p.pid, signal.SIGKILL)
    p.communicate(timeout=20)
    assert p.returncode == -signal.SIGKILL
    assert log.read_text().split()[-1] == "1"      # nothing ran: the process held the pin ON ...
    n = len(wd.read_bytes())
    time.sleep(0.5)
    data = wd.read_bytes()
    # ... and stopped kicking without the magic close: a real watchdog resets the board, which
    # releases the pin, and the relay board's pull resistor de-energises the coil
    assert len(data) == n and not data.endswith(b"V") and n > 3
