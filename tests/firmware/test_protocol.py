"""The host side of the serial protocol (tclfleet.firmware.protocol)."""

from __future__ import annotations

import struct

from hypothesis import given
from hypothesis import strategies as st

from tclfleet.firmware import protocol as pr


def test_crc_check_value():
    assert pr.crc16(b"123456789") == 0x29B1


@given(st.binary(max_size=300))
def test_cobs_round_trip(data):
    enc = pr.cobs_encode(data)
    assert 0 not in enc
    assert pr.cobs_decode(enc) == data


@given(st.integers(0, 255), st.integers(0, 255), st.binary(max_size=pr.MAX_PAYLOAD))
def test_frame_round_trip(mtype, seq, payload):
    wire = pr.encode(mtype, seq, payload)
    assert wire.endswith(b"\x00") and 0 not in wire[:-1]
    r = pr.FrameReader()
    (f,) = r.feed(wire)
    assert (f.type, f.seq, f.payload) == (mtype, seq, payload)
    assert r.counters["ok"] == 1


@given(st.binary(max_size=200))
def test_reader_never_raises_and_counts(data):
    r = pr.FrameReader()
    frames = r.feed(data)
    c = r.counters
    assert c["frames"] == c["ok"] + c["bad_cobs"] + c["bad_len"] + c["bad_crc"] + c["bad_version"]
    assert len(frames) == c["ok"]
    assert len(r.buf) <= r.max_encoded


def test_reader_rejects_and_recovers():
    r = pr.FrameReader()
    good = pr.encode(pr.PING, 1)
    bad_crc = bytearray(good)
    bad_crc[2] ^= 0x80
    assert r.feed(bytes(bad_crc)) == []
    assert r.counters["bad_crc"] == 1
    assert r.feed(bytes(range(1, 200)) + b"\x00") == []      # longer than any frame
    assert r.counters["bad_len"] == 1
    assert r.feed(pr.encode(pr.PING, 2, version=2)) == []
    assert r.counters["bad_version"] == 1
    assert r.feed(b"\x00\x00\x00") == []                     # idle delimiters are not frames
    (f,) = r.feed(b"\x05\x01\x00" + good)                     # a garbage frame, then a good one
    assert f.seq == 1
    assert r.counters["bad_cobs"] + r.counters["bad_len"] + r.counters["bad_crc"] == 3


def test_payload_layouts_match_firmware_sizes():
    # sizes checked by the firmware's handlers (main.cpp)
    assert len(pr.config_payload(0.01, 5, "locked", 4.0, 0.5, False, 0.5, 4)) == 20
    assert len(pr.agent_payload(0, 1, 2, 3, 4, 5, 6, 0.5, 1, -3, 7, 8)) == 43
    assert len(pr.tick_payload(0.0, 1.0, [1.0] * 4)) == 26
    assert struct.calcsize(pr.LAYOUTS[pr.PONG]) == 14
    assert struct.calcsize(pr.LAYOUTS[pr.STATS]) == 36
    assert struct.calcsize(pr.LAYOUTS[pr.AGENT]) == 17
    assert len(pr.tick_payload(0.0, 1.0, [1.0] * 6)) <= pr.MAX_PAYLOAD
