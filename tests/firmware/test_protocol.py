"""The host side of the serial protocol (tclfleet.firmware.protocol)."""

from __future__ import annotations

import struct

import pytest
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
    assert r.feed(pr.encode(pr.PING, 2, version=1)) == []
    assert r.counters["bad_version"] == 1
    assert r.feed(b"\x00\x00\x00") == []                     # idle delimiters are not frames
    (f,) = r.feed(b"\x05\x01\x00" + good)                     # a garbage frame, then a good one
    assert f.seq == 1
    assert r.counters["bad_cobs"] + r.counters["bad_len"] + r.counters["bad_crc"] == 3


def test_payload_layouts_match_firmware_sizes():
    # sizes checked by the firmware's handlers (main.cpp)
    assert pr.PROTO_VERSION == 2
    assert len(pr.config_payload(0.01, 5, "locked", 4.0, 0.5, False, 0.5, 4)) == 30 == pr.PAYLOAD_SIZES[pr.CONFIG]
    assert len(pr.agent_payload(0, 1, 2, 3, 4, 5, 6, 0.5, 1, -3, 7, 8)) == 43 == pr.PAYLOAD_SIZES[pr.SET_AGENT]
    assert struct.calcsize(pr.LAYOUTS[pr.TICK_ONE]) == 19 == pr.PAYLOAD_SIZES[pr.TICK_ONE]
    assert len(pr.tick_payload(0.0, 1.0, [1.0] * 4)) == 26
    assert len(pr.tick_payload(0.0, 1.0, [1.0] * 4, dd=[0.1, None, -0.2, 0.0])) == 34
    assert struct.calcsize(pr.LAYOUTS[pr.PONG]) == 14
    assert struct.calcsize(pr.LAYOUTS[pr.STATS]) == 36
    assert struct.calcsize(pr.LAYOUTS[pr.AGENT]) == 31
    assert struct.calcsize(pr.LAYOUTS[pr.TICK_ONE_RESULT]) == 30
    # six agents with a duty offset each fit; the biggest TICK_RESULT (16 samples, 6 agents) too
    assert len(pr.tick_payload(0.0, 1.0, [1.0] * 6, dd=[0.0] * 6)) == 46 <= pr.MAX_PAYLOAD
    assert 7 + 16 + 1 + 2 * 6 <= pr.MAX_PAYLOAD


def test_config_payload_carries_the_lockout():
    from edge_agent.law import LawConfig

    cfg = LawConfig(dt=0.01, samples_per_tick=5, min_on=0.2, min_off=0.25, arc_edges="centred", cycle_factor=1.25,
                    arc_anchor="start")
    v = struct.unpack(pr.LAYOUTS[pr.CONFIG], pr.law_config_payload(cfg, 4))
    assert v[7:] == (4, 20, 25, 1, 1, 1.25)


def test_duty_offsets_on_the_wire():
    assert pr.duty_to_wire(None) == pr.DUTY_NONE == -32768
    assert pr.duty_to_wire(0.0375) == 375 and pr.duty_to_wire(-0.15) == -1500
    assert pr.duty_to_wire(9.0) == 32767 and pr.duty_to_wire(-9.0) == -32767     # never the sentinel
    assert pr.duty_from_wire(pr.DUTY_NONE) is None
    assert abs(pr.duty_from_wire(-1500) + 0.15) < 1e-12
    pl = pr.tick_payload(1.0, 2.0, [1.0, 1.1], dd=[0.12, None])
    t, a, flags, n, f0, f1, q0, q1 = struct.unpack("<ffBB2f2h", pl)
    assert flags & pr.TICK_FLAG_DUTY and n == 2 and (q0, q1) == (1200, pr.DUTY_NONE)
    assert not pr.tick_payload(1.0, 2.0, [1.0], flags=pr.TICK_FLAG_DUTY)[8] & pr.TICK_FLAG_DUTY
    with pytest.raises(ValueError):
        pr.tick_payload(0.0, 0.0, [], dd=[0.1])


def test_tick_result_reports_lockouts():
    pl = struct.pack("<IHB", 7, 100, 3) + bytes([1, 3, 0]) + bytes([2]) + struct.pack("<2H", 5, 0)
    r = pr.parse_tick_result(pl)
    assert (r.tick_count, r.samples, r.lockouts) == (7, [1, 3, 0], [5, 0])


def test_reader_remembers_another_version():
    r = pr.FrameReader()
    assert r.feed(pr.encode(pr.NACK, 3, bytes([pr.PING, pr.NACK_BAD_VERSION]), version=1)) == []
    assert r.other_version == 1 and r.counters["bad_version"] == 1
