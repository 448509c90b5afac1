"""Serial protocol of the tclfleet firmware, version 2 (host side; mirrors firmware/lib/tclcore/tclproto.h).

Wire: ``COBS(body) 0x00`` with ``body = ver type seq payload crc16_le`` and CRC-16/CCITT-FALSE
over ``ver..payload``. Little endian, reals are float32. Message layouts: :data:`LAYOUTS` and
firmware/README.md.

Version 2 adds the regulation duty channel: ``CONFIG`` carries the compressor lock-out
(``min_on``/``min_off`` in samples, u16), ``arc_edges`` (u8: 0 retreat, 1 centred) and
``arc_anchor`` (u8: 0 centre, 1 start) and ``cycle_factor`` (f32); ``TICK`` (with flag bit 1) and ``TICK_ONE`` carry duty offsets as **int16
in units of 1e-4 duty** (:data:`DUTY_LSB`; :data:`DUTY_NONE` = −32768 means "own duty", i.e.
``set_duty(None)``) — float32 would not fit six agents in ``TICK``'s 51 bytes; the results report
the lock-out counts. A CRC-valid frame of another version is counted and answered with
NACK 5 "bad version" (the NACK frame itself carries the board's version).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field

PROTO_VERSION = 2
MAX_BODY = 56
HEADER = 3
MAX_PAYLOAD = MAX_BODY - HEADER - 2

PING, GET_STATS, SET_MODE, CONFIG, SET_AGENT, TICK, GET_AGENT, RESET_STATS, TICK_ONE = range(1, 10)
ACK, PONG, STATS, TICK_RESULT, AGENT, TICK_ONE_RESULT, HELLO, NACK = 0x80, 0x81, 0x82, 0x86, 0x87, 0x89, 0x90, 0xFF
HOST_TYPES = {PING, GET_STATS, SET_MODE, CONFIG, SET_AGENT, TICK, GET_AGENT, RESET_STATS, TICK_ONE}
TICK_ONE_MODES = {"law": 0, "free": 1, "thermostat": 2}
MODE_STANDALONE, MODE_BRIDGED = 0, 1
NACK_BAD_TYPE, NACK_BAD_LENGTH, NACK_BAD_ARG, NACK_BAD_STATE, NACK_BAD_VERSION = 1, 2, 3, 4, 5
TICK_FLAG_NO_LEDS = 1
TICK_FLAG_DUTY = 2              # TICK: dd[n] i16 follow f[n]
DUTY_LSB = 1e-4                 # duty offsets on the wire: int16 × 1e-4
DUTY_NONE = -32768              # "own duty" (set_duty(None))
ARC_EDGES = {"retreat": 0, "centred": 1}
ARC_ANCHORS = {"centre": 0, "start": 1}
COUNTER_NAMES = ("frames", "ok", "bad_cobs", "bad_len", "bad_crc", "bad_version", "bad_type", "bad_arg")

# struct formats of the fixed payloads ("<" little endian)
LAYOUTS = {
    SET_MODE: "<B",                        # mode
    # dt m phase_mode lock_gain max_rate_dev guard guard_margin n_agents min_on min_off (samples) arc_edges
    # arc_anchor cycle_factor
    CONFIG: "<fBBffBfBHHBBf",
    SET_AGENT: "<B8fhff",                  # idx P R C Ta Ts delta d f_nat k T0 theta0
    GET_AGENT: "<B",                       # idx
    TICK_ONE: "<BBBhfffh",                 # idx mode(0 law, 1 free, 2 thermostat) flags k t alpha f dd(1e-4)
    # idx tick_count m bits(bit j = sample j) T theta s guard overrides lockouts held duty(NaN: own d)
    TICK_ONE_RESULT: "<BIBHffBbHHIf",
    ACK: "<B",                             # acknowledged type
    NACK: "<BB",                           # type, code
    PONG: "<BBBBBBII",                     # proto fw mode n_agents max_agents max_samples tick_count uptime_ms
    STATS: "<8IHH",                        # counters..., last tick compute time (us), SRAM never touched (B)
    AGENT: "<BfffBbHffIH",                 # idx T theta f s guard overrides duty(NaN: own d) arc held lockouts
    HELLO: "<BBBB",                        # proto fw mode reset_flags (MCUSR)
}
# payload sizes the board accepts for the fixed-size host frames (TICK: 10 + n·4, or 10 + n·6 with
# TICK_FLAG_DUTY)
PAYLOAD_SIZES = {PING: 0, GET_STATS: 0, SET_MODE: 1, CONFIG: 30, SET_AGENT: 43, GET_AGENT: 1, RESET_STATS: 0,
                 TICK_ONE: 19}


def crc16(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    out = bytearray([0])
    code_pos, code = 0, 1
    for b in data:
        if b == 0:
            out[code_pos] = code
            code_pos, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_pos] = code
                code_pos, code = len(out), 1
                out.append(0)
    out[code_pos] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Decode one COBS block (no delimiter); None when invalid."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0 or i + code > n:
            return None
        block = data[i + 1:i + code]
        if 0 in block:
            return None
        out += block
        i += code
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode(mtype: int, seq: int, payload: bytes = b"", version: int = PROTO_VERSION) -> bytes:
    """Wire bytes of one frame (COBS + delimiter)."""
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    body = bytes([version, mtype & 0xFF, seq & 0xFF]) + payload
    return cobs_encode(body + struct.pack("<H", crc16(body))) + b"\x00"


@dataclass
class Frame:
    type: int
    seq: int
    payload: bytes

    def unpack(self) -> tuple:
        return struct.unpack(LAYOUTS[self.type], self.payload)


@dataclass
class FrameReader:
    """Byte stream → frames, with the firmware's drop-and-count rules (same counters)."""

    max_encoded: int = MAX_BODY + MAX_BODY // 254 + 1
    buf: bytearray = field(default_factory=bytearray)
    overflow: bool = False
    counters: dict = field(default_factory=lambda: dict.fromkeys(COUNTER_NAMES, 0))
    other_version: int | None = None      # version byte of the last CRC-valid frame of another version

    def feed(self, data: bytes) -> list[Frame]:
        frames = []
        for b in data:
            if b != 0:
                if len(self.buf) < self.max_encoded:
                    self.buf.append(b)
                else:
                    self.overflow = True
                continue
            if not self.buf and not self.overflow:
                continue
            c = self.counters
            c["frames"] += 1
            raw, over = bytes(self.buf), self.overflow
            self.buf.clear()
            self.overflow = False
            if over:
                c["bad_len"] += 1
                continue
            body = cobs_decode(raw)
            if body is None:
                c["bad_cobs"] += 1
                continue
            if len(body) < HEADER + 2 or len(body) > MAX_BODY:
                c["bad_len"] += 1
                continue
            if crc16(body[:-2]) != struct.unpack("<H", body[-2:])[0]:
                c["bad_crc"] += 1
                continue
            if body[0] != PROTO_VERSION:
                c["bad_version"] += 1
                self.other_version = body[0]
                continue
            c["ok"] += 1
            frames.append(Frame(body[1], body[2], body[3:-2]))
        return frames


# ---- payload builders ---------------------------------------------------------------------------

def config_payload(dt: float, m: int, phase_mode: str | int, lock_gain: float, max_rate_dev: float, guard: bool,
                   guard_margin: float, n_agents: int, min_on: int = 0, min_off: int = 0,
                   arc_edges: str | int = "retreat", cycle_factor: float = 1.0, arc_anchor: str | int = "centre") -> bytes:
    """CONFIG payload; ``min_on``/``min_off``: the lock-out in samples (``LawConfig.lockout_samples()``)."""
    mode = {"locked": 0, "absolute": 1}.get(phase_mode, phase_mode)
    edges = ARC_EDGES.get(arc_edges, arc_edges)
    anchor = ARC_ANCHORS.get(arc_anchor, arc_anchor)
    return struct.pack(LAYOUTS[CONFIG], dt, m, int(mode), lock_gain, max_rate_dev, int(bool(guard)), guard_margin,
                       n_agents, min(int(min_on), 0xFFFF), min(int(min_off), 0xFFFF), int(edges), int(anchor),
                       cycle_factor)


def law_config_payload(cfg, n_agents: int) -> bytes:
    """CONFIG payload of an :class:`edge_agent.law.LawConfig`."""
    on, off = cfg.lockout_samples()
    return config_payload(cfg.dt, cfg.samples_per_tick, cfg.phase_mode, cfg.lock_gain, cfg.max_rate_dev, cfg.guard,
                          cfg.guard_margin, n_agents, on, off, cfg.arc_edges, cfg.cycle_factor,
                          getattr(cfg, "arc_anchor", "centre"))


def duty_to_wire(dd: float | None) -> int:
    """A duty offset as the int16 of the wire (1e-4 duty, rounded, clipped); None → DUTY_NONE."""
    if dd is None:
        return DUTY_NONE
    return max(-32767, min(32767, round(float(dd) / DUTY_LSB)))


def duty_from_wire(q: int) -> float | None:
    return None if q == DUTY_NONE else q * DUTY_LSB


def agent_payload(idx: int, P, R, C, Ta, Ts, delta, d, f_nat, k: int, T0, theta0) -> bytes:
    return struct.pack(LAYOUTS[SET_AGENT], idx, P, R, C, Ta, Ts, delta, d, f_nat, k, T0, theta0)


def tick_payload(t: float, alpha: float, f: list[float] | tuple = (), flags: int = 0, dd=None) -> bytes:
    """TICK payload. ``dd``: one duty offset per agent (None entries: own duty), sent with
    TICK_FLAG_DUTY — needs ``f`` for every agent too; without it every agent runs its own duty."""
    f = list(f)
    if dd is None:
        return struct.pack(f"<ffBB{len(f)}f", t, alpha, flags & ~TICK_FLAG_DUTY, len(f), *f)
    dd = list(dd)
    if len(dd) != len(f) or not f:
        raise ValueError(f"dd needs one value per agent, with f: got {len(dd)} dd for {len(f)} f")
    return struct.pack(f"<ffBB{len(f)}f{len(f)}h", t, alpha, flags | TICK_FLAG_DUTY, len(f), *f,
                       *(duty_to_wire(x) for x in dd))


@dataclass
class TickResult:
    tick_count: int
    compute_us: int
    samples: list[int]        # per sample: bit i = agent i ON
    lockouts: list[int] = field(default_factory=list)    # per agent: ticks the lock-out held back a switch


def parse_tick_result(payload: bytes) -> TickResult:
    tick, us, m = struct.unpack_from("<IHB", payload)
    n = payload[7 + m]
    return TickResult(tick, us, list(payload[7:7 + m]), list(struct.unpack_from(f"<{n}H", payload, 8 + m)))


class ProtocolError(RuntimeError):
    """No (or a wrong) answer from the board."""


class BoardLink:
    """Request/response over any pyserial-like object (``read``/``write``; a real port or the
    emulator's ``socket://`` URL). Unsolicited HELLO frames (board resets) are recorded."""

    def __init__(self, ser, timeout: float = 2.0) -> None:
        self.ser = ser
        self.timeout = timeout
        self.reader = FrameReader()
        self.seq = 0
        self.hellos: list[Frame] = []
        self.pending: list[Frame] = []

    def send(self, mtype: int, payload: bytes = b"") -> int:
        self.seq = (self.seq + 1) & 0xFF
        self.ser.write(encode(mtype, self.seq, payload))
        return self.seq

    def _read_frames(self) -> list[Frame]:
        data = self.ser.read(max(1, getattr(self.ser, "in_waiting", 0) or 1))
        frames = self.reader.feed(data) if data else []
        for f in frames:
            if f.type == HELLO:
                self.hellos.append(f)
        return frames

    def wait(self, seq: int, timeout: float | None = None) -> Frame:
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            for i, f in enumerate(self.pending):
                if f.seq == seq and f.type != HELLO:
                    return self.pending.pop(i)
            if time.monotonic() > deadline:
                other = self.reader.other_version
                hint = f" (the board speaks protocol version {other}, this host {PROTO_VERSION})" \
                    if other is not None else ""
                raise ProtocolError(f"no answer to seq {seq} within {self.timeout} s{hint}")
            self.pending.extend(self._read_frames())
            self.pending = [f for f in self.pending if f.type != HELLO][-64:]

    def request(self, mtype: int, payload: bytes = b"", expect: int | None = None,
                timeout: float | None = None) -> Frame:
        f = self.wait(self.send(mtype, payload), timeout)
        if expect is not None and f.type != expect:
            detail = f" (NACK code {f.payload[1]})" if f.type == NACK and len(f.payload) == 2 else ""
            raise ProtocolError(f"expected type 0x{expect:02x} for 0x{mtype:02x}, got 0x{f.type:02x}{detail}")
        return f

    # convenience
    def ping(self, timeout: float | None = None) -> dict:
        v = self.request(PING, expect=PONG, timeout=timeout).unpack()
        return dict(zip(("proto", "fw", "mode", "n_agents", "max_agents", "max_samples", "tick_count", "uptime_ms"),
                        v))

    def stats(self) -> dict:
        v = self.request(GET_STATS, expect=STATS).unpack()
        return {**dict(zip(COUNTER_NAMES, v[:8])), "compute_us": v[8], "sram_untouched": v[9]}

    def set_mode(self, mode: int) -> None:
        self.request(SET_MODE, struct.pack("<B", mode), expect=ACK)

    def tick(self, t: float, alpha: float, f=(), flags: int = 0, dd=None) -> TickResult:
        """One TICK of all agents; ``dd``: per-agent duty offsets (None: every agent at its own duty)."""
        return parse_tick_result(self.request(TICK, tick_payload(t, alpha, list(f), flags, dd),
                                              expect=TICK_RESULT).payload)

    def tick_one(self, idx: int, mode: str, t: float, alpha: float, f: float, k: int, flags: int = 0,
                 timeout: float | None = None, dd: float | None = None) -> dict:
        """One control tick of one agent (the bridge's path) with duty offset ``dd`` (None: own
        duty); returns its samples and state."""
        pl = struct.pack(LAYOUTS[TICK_ONE], idx, TICK_ONE_MODES[mode], flags, k, t, alpha, f, duty_to_wire(dd))
        v = self.request(TICK_ONE, pl, expect=TICK_ONE_RESULT, timeout=timeout).unpack()
        r = dict(zip(("idx", "tick_count", "m", "bits", "T", "theta", "s", "guard", "overrides", "lockouts", "held",
                      "duty"), v))
        r["duty"] = None if r["duty"] != r["duty"] else r["duty"]     # NaN: own duty
        r["samples"] = [(r["bits"] >> j) & 1 for j in range(r["m"])]
        return r

    def agent(self, idx: int) -> dict:
        v = self.request(GET_AGENT, struct.pack("<B", idx), expect=AGENT).unpack()
        a = dict(zip(("idx", "T", "theta", "f", "s", "guard", "overrides", "duty", "arc", "held", "lockouts"), v))
        a["duty"] = None if a["duty"] != a["duty"] else a["duty"]     # NaN: own duty
        return a

    def load_vector(self, vec: dict) -> None:
        """Configure the board (bridged mode) with a golden vector's law (lock-out and duty channel
        included) and TCLs."""
        from .golden import law_config

        self.set_mode(MODE_BRIDGED)
        self.request(CONFIG, law_config_payload(law_config(vec["config"]), len(vec["tcls"])), expect=ACK)
        for i, p in enumerate(vec["tcls"]):
            self.request(SET_AGENT, agent_payload(i, p["P"], p["R"], p["C"], p["Ta"], p["Ts"], p["delta"], p["d"],
                                                  p["f_nat"], p["k"], p["T0"], p["theta0"]), expect=ACK)
