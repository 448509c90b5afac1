"""PlatformIO offline: `pio run -e uno_offline` builds the same firmware as the Makefile (and it
runs the paper's sequence in the emulator), `pio test -e native_offline` runs the core's host
unit tests. Needs the `firmware` extra (platformio, scons==4.11.1); skipped without it."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from tclfleet.firmware import FIRMWARE_DIR, GOLDEN_DIR, build, golden
from tclfleet.firmware.emulator import Emulator, led_samples

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("platformio") is None or importlib.util.find_spec("SCons") is None,
    reason="PlatformIO not installed (pip install '.[firmware]')")


@pytest.fixture(scope="module")
def pio_elf(toolchain):
    from tclfleet.firmware.pio import run_pio
    r = run_pio(["run", "-e", "uno_offline"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "[SUCCESS]" in r.stdout
    elf = FIRMWARE_DIR / ".pio" / "build" / "uno_offline" / "program.elf"
    assert elf.is_file() and elf.with_suffix(".hex").is_file()
    return elf


def test_pio_build_matches_makefile(pio_elf, firmware_elf):
    a, b = build.memory_usage(pio_elf), build.memory_usage(firmware_elf)
    assert abs(a["flash_bytes"] - b["flash_bytes"]) <= 64, (a, b)
    assert a["sram_static_bytes"] == b["sram_static_bytes"]


def test_pio_firmware_runs_the_sequence(pio_elf, harness):
    with Emulator(pio_elf, harness=harness, sim_seconds=7.0) as emu:
        emu.wait(timeout=120)
    s, _ = led_samples(emu.events, 10_000_000, 650)
    ref = golden.expected_samples(golden.load(GOLDEN_DIR / "da_hardware4.json"))[:650]
    assert golden.compare(ref, np.array(s, dtype=np.int8)).ok


def test_pio_test_native(toolchain):
    from tclfleet.firmware.pio import run_pio
    r = run_pio(["test", "-e", "native_offline"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "0 failures" in r.stdout and "PASSED" in r.stdout
