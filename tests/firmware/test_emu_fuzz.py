"""10⁴ fuzzed serial frames into the emulated board: it keeps running (no reset, the control
loop keeps real time), answers every well-formed request exactly once (and every CRC-valid frame
of another protocol version with NACK "bad version"), and counts every bad frame exactly as the
host-side model of the same decoder does."""

from __future__ import annotations

import random
import time

import numpy as np

from tclfleet.firmware import GOLDEN_DIR, golden
from tclfleet.firmware import protocol as pr
from tclfleet.firmware.emulator import Emulator

N_FRAMES = 10_000
IN_FLIGHT = 48      # bytes per batch: with our PING it fits the board's 64-byte receive ring
UNSAFE = {pr.RESET_STATS}          # would clear the counters being checked


def fuzz_frames(rng: random.Random, n: int) -> list[bytes]:
    host = sorted(pr.HOST_TYPES - UNSAFE)
    unknown = [t for t in range(256) if t not in pr.HOST_TYPES]
    good_len = {**pr.PAYLOAD_SIZES, pr.TICK: 26}

    def rbytes(k):
        return bytes(rng.randrange(256) for _ in range(k))

    def valid():
        t = rng.choice(host)
        pl = rbytes(good_len[t])
        if t == pr.SET_MODE:
            pl = bytes([rng.randrange(2, 256)])           # invalid modes only: stay standalone
        if t == pr.TICK:
            pl = pr.tick_payload(rng.uniform(-10, 10), rng.uniform(-7, 7), [rng.uniform(0, 2) for _ in range(4)])
        return pr.encode(t, rng.randrange(128), pl)

    out = []
    for _ in range(n):
        kind = rng.randrange(8)
        if kind == 0:                                      # garbage (may contain delimiters)
            out.append(rbytes(rng.randrange(1, 80)) + b"\x00")
        elif kind == 1:                                    # one corrupted byte
            w = bytearray(valid())
            i = rng.randrange(len(w) - 1)
            w[i] ^= 1 << rng.randrange(8)
            out.append(bytes(w))
        elif kind == 2:                                    # truncated
            w = valid()
            out.append(w[:rng.randrange(1, len(w) - 1)] + b"\x00")
        elif kind == 3:                                    # unknown type
            out.append(pr.encode(rng.choice(unknown), rng.randrange(128), rbytes(rng.randrange(0, 20))))
        elif kind == 4:                                    # known type, wrong length
            t = rng.choice(host)
            k = rng.choice([x for x in range(0, 48) if x != good_len[t] and not (t == pr.TICK and (x - 10) % 4 == 0)])
            out.append(pr.encode(t, rng.randrange(128), rbytes(k)))
        elif kind == 5:                                    # longer than any frame
            out.append(bytes(rng.randrange(1, 256) for _ in range(rng.randrange(60, 200))) + b"\x00")
        elif kind == 6:                                    # wrong protocol version
            out.append(pr.encode(pr.PING, rng.randrange(128),
                                 version=rng.choice([v for v in range(256) if v != pr.PROTO_VERSION])))
        else:                                              # well-formed, random contents
            out.append(valid())
    return out


def batches(frames: list[bytes]):
    """Frames grouped so that at most IN_FLIGHT bytes are unanswered (a longer frame goes alone):
    the host-side flow control of the protocol (firmware/README.md)."""
    cur, size = [], 0
    for f in frames:
        if cur and size + len(f) > IN_FLIGHT:
            yield cur
            cur, size = [], 0
        cur.append(f)
        size += len(f)
    if cur:
        yield cur


def test_fuzz_frames(firmware_elf, harness):
    rng = random.Random(20261213)
    frames = fuzz_frames(rng, N_FRAMES)
    model = pr.FrameReader()
    model_valid = model.feed(b"".join(frames))
    assert not [f for f in model_valid if f.type in UNSAFE or (f.type == pr.SET_MODE and f.payload in (b"\0", b"\1"))]
    with Emulator(firmware_elf, harness=harness) as emu, emu.open() as ser:
        link = pr.BoardLink(ser, timeout=5)
        deadline = time.monotonic() + 10
        while True:
            try:
                first = link.ping(timeout=0.5)
                break
            except pr.ProtocolError:
                assert time.monotonic() < deadline
        link.request(pr.RESET_STATS, expect=pr.ACK)
        boot_hellos = len(link.hellos)        # the power-on HELLO, if we connected before it was sent
        replies = 0
        version_nacks = 0
        for bi, batch in enumerate(batches(frames)):
            seq = 128 + bi % 128
            ser.write(b"".join(batch) + pr.encode(pr.PING, seq))
            deadline = time.monotonic() + 10
            done = False
            while not done:
                assert time.monotonic() < deadline, f"no PONG after batch {bi}"
                for f in link.reader.feed(ser.read(max(1, ser.in_waiting))):
                    assert f.type != pr.HELLO, "the board reset during the fuzz"
                    if f.type == pr.PONG and f.seq == seq:
                        done = True
                    else:
                        replies += 1
                        version_nacks += f.type == pr.NACK and f.payload[1:] == bytes([pr.NACK_BAD_VERSION])
        stats = link.stats()
        last = link.ping()
        # still computing correctly: the first 40 ticks of the hardware vector
        vec = golden.load(GOLDEN_DIR / "da_hardware4.json")
        link.load_vector(vec)
        masks = [link.tick(tk["t"], tk["alpha"], tk["f"], flags=pr.TICK_FLAG_NO_LEDS).samples
                 for tk in vec["ticks"][:40]]
        assert len(link.hellos) == boot_hellos, "the board reset during the fuzz"
    exp = model.counters
    # every counter of the board equals the model's (+1 frame/ok for each of our PINGs)
    pings = bi + 2                        # our PINGs and the GET_STATS itself
    assert stats["frames"] == exp["frames"] + pings
    assert stats["ok"] == exp["ok"] + pings
    for k in ("bad_cobs", "bad_len", "bad_crc", "bad_version"):
        assert stats[k] == exp[k], (k, stats, exp)
    assert stats["bad_type"] == sum(f.type not in pr.HOST_TYPES for f in model_valid)
    assert stats["bad_arg"] >= sum(1 for f in model_valid if f.type in pr.HOST_TYPES and f.type != pr.TICK
                                   and len(f.payload) != pr.PAYLOAD_SIZES[f.type])
    # one answer per well-formed frame, and a NACK "bad version" per CRC-valid frame of another version
    assert version_nacks == exp["bad_version"] > 0
    assert replies == exp["ok"] + exp["bad_version"], "one answer per well-formed frame"
    assert sum(exp[k] for k in ("bad_cobs", "bad_len", "bad_crc", "bad_version")) > 0.5 * N_FRAMES
    # the standalone control loop kept real time all along: one tick per 50 ms of uptime
    assert last["mode"] == pr.MODE_STANDALONE
    assert last["uptime_ms"] > first["uptime_ms"]
    assert abs(last["tick_count"] * 50 - last["uptime_ms"]) < 200
    ref = golden.expected_samples(vec)[:40 * 5]
    assert golden.compare(ref, golden.samples_from_masks(masks, 4)).mismatches == 0
    assert np.all(np.isfinite(list(stats.values())))
    # SRAM budget under every handler: peak use (stack included) within half of the 2 KB
    assert 2048 - stats["sram_untouched"] <= 1024, stats
