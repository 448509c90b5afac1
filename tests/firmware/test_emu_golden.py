"""Golden vectors inside the emulated Uno (float32, avr-libc math): the vector's inputs go over
the serial protocol (bridged mode, one TICK frame per control tick) and the switch samples come
back in TICK_RESULT frames."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tclfleet.firmware import GOLDEN_DIR, golden
from tclfleet.firmware import protocol as pr
from tclfleet.firmware.emulator import Emulator


@pytest.fixture(scope="module")
def emu(firmware_elf, harness):
    with Emulator(firmware_elf) as e:
        yield e


@pytest.mark.parametrize("name", ["da_hardware4", "da_case1_small"])
def test_golden_on_avr(emu, name):
    vec = golden.load(GOLDEN_DIR / f"{name}.json")
    n = len(vec["tcls"])
    with emu.open() as ser:
        link = pr.BoardLink(ser)
        deadline = time.monotonic() + 10
        while True:                      # the board may still be booting
            try:
                link.ping(timeout=0.5)
                break
            except pr.ProtocolError:
                assert time.monotonic() < deadline
        link.load_vector(vec)
        masks = [link.tick(tk["t"], tk["alpha"], tk["f"], flags=pr.TICK_FLAG_NO_LEDS).samples for tk in vec["ticks"]]
        agents = [link.agent(i) for i in range(n)]
        stats = link.stats()
        link.set_mode(pr.MODE_STANDALONE)
    got = golden.samples_from_masks(masks, n)
    cmp = golden.compare(golden.expected_samples(vec), got)
    assert cmp.ok, cmp.as_dict()
    np.testing.assert_allclose([a["T"] for a in agents], vec["expected"]["T_end"], atol=1e-3)
    dth = np.angle(np.exp(1j * (np.array([a["theta"] for a in agents]) - vec["expected"]["theta_end"])))
    assert np.max(np.abs(dth)) < 1e-3
    assert [a["overrides"] for a in agents] == vec["expected"]["overrides"]
    assert stats["bad_crc"] == stats["bad_cobs"] == stats["bad_len"] == 0
