// tclproto — the serial protocol of the tclfleet firmware (version 2), header-only, no Arduino.
//
// A frame on the wire is COBS(body) followed by one 0x00 delimiter, where
//   body = ver(1) type(1) seq(1) payload(0..MAX_PAYLOAD) crc16(2, little endian)
// and crc16 is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over ver..payload.
// All multi-byte fields are little endian; reals are IEEE-754 float32.
// The message types and their payloads are documented in firmware/README.md and mirrored in
// tclfleet/firmware/protocol.py.
//
// FrameReader turns a byte stream into validated frames. Any input — garbage, truncated frames,
// bad CRC, frames longer than the buffer — is dropped and counted; nothing blocks or grows. A
// CRC-valid frame of another protocol version is counted (bad_version) and flagged so that the
// application answers NACK 5 "bad version" (in its own version: the host learns which it is).
//
// Version 2 (regulation duty channel): CONFIG carries the lock-out, arc_edges and cycle_factor;
// TICK / TICK_ONE a duty offset (int16, 1e-4 duty); the results report the lock-out counts.
#ifndef TCLPROTO_H
#define TCLPROTO_H

#include <stdint.h>
#include <string.h>

namespace tclp {

static const uint8_t PROTO_VERSION = 2;
static const uint8_t MAX_BODY = 56;                  // ver+type+seq+payload+crc
static const uint8_t HEADER = 3;
static const uint8_t MAX_PAYLOAD = MAX_BODY - HEADER - 2;
static const uint8_t MAX_ENCODED = MAX_BODY + MAX_BODY / 254 + 1;

enum MsgType {
    // host -> board
    MSG_PING = 0x01,
    MSG_GET_STATS = 0x02,
    MSG_SET_MODE = 0x03,
    MSG_CONFIG = 0x04,
    MSG_SET_AGENT = 0x05,
    MSG_TICK = 0x06,
    MSG_GET_AGENT = 0x07,
    MSG_RESET_STATS = 0x08,
    MSG_TICK_ONE = 0x09,     // one agent, with its own mode and slot (the bridge's agents)
    // board -> host
    MSG_ACK = 0x80,
    MSG_PONG = 0x81,
    MSG_STATS = 0x82,
    MSG_TICK_RESULT = 0x86,
    MSG_AGENT = 0x87,
    MSG_TICK_ONE_RESULT = 0x89,
    MSG_HELLO = 0x90,   // sent once after every reset
    MSG_NACK = 0xFF
};

enum NackCode { NACK_BAD_TYPE = 1, NACK_BAD_LENGTH = 2, NACK_BAD_ARG = 3, NACK_BAD_STATE = 4, NACK_BAD_VERSION = 5 };

// duty offsets on the wire: int16 in units of DUTY_LSB; DUTY_NONE = "own duty" (set_duty(None))
static const int16_t DUTY_NONE = -32768;
static const float DUTY_LSB = 1e-4f;

inline uint16_t crc16(const uint8_t* p, uint8_t n) {
    uint16_t crc = 0xFFFF;
    for (uint8_t i = 0; i < n; i++) {
        crc ^= (uint16_t)p[i] << 8;
        for (uint8_t b = 0; b < 8; b++) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

// COBS encode n bytes into out (capacity >= n + n/254 + 1); returns the encoded length
// (without the 0x00 delimiter).
inline uint8_t cobs_encode(const uint8_t* in, uint8_t n, uint8_t* out) {
    uint8_t code_pos = 0, code = 1, o = 1;
    for (uint8_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_pos] = code;
            code_pos = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_pos] = code;
                code_pos = o++;
                code = 1;
            }
        }
    }
    out[code_pos] = code;
    return o;
}

// COBS decode in place (buf holds n encoded bytes, no delimiter). Returns the decoded length,
// or -1 when the input is not valid COBS (a zero byte inside, or a code running past the end).
inline int16_t cobs_decode(uint8_t* buf, uint8_t n) {
    uint8_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = buf[i];
        if (code == 0 || (uint16_t)i + code > n) return -1;
        i++;
        for (uint8_t k = 1; k < code; k++) {
            if (buf[i] == 0) return -1;
            buf[o++] = buf[i++];
        }
        if (code != 0xFF && i < n) buf[o++] = 0;
    }
    return o;
}

struct Counters {
    uint32_t frames;      // delimited, non-empty frames seen
    uint32_t ok;          // valid frames handed to the application
    uint32_t bad_cobs;    // not decodable as COBS
    uint32_t bad_len;     // shorter than a header + CRC, or longer than MAX_BODY
    uint32_t bad_crc;
    uint32_t bad_version;
    uint32_t bad_type;    // counted by the application (unknown type)
    uint32_t bad_arg;     // counted by the application (bad payload length / value)
};
static const uint8_t N_COUNTERS = 8;

// Feeds bytes in, yields validated frames (ver checked, CRC checked; type left to the caller).
class FrameReader {
  public:
    uint8_t buf[MAX_ENCODED];
    uint8_t len;
    uint8_t overflow;
    uint8_t wrong_version;   // set when the last frame was CRC-valid but of another version (body in buf)
    Counters c;

    FrameReader() : wrong_version(0) { reset(); memset(&c, 0, sizeof(c)); }
    void reset() { len = 0; overflow = 0; }

    // Returns the decoded body length (>= HEADER, CRC stripped) when byte completes a valid frame;
    // the body is then in buf[0..n). Returns 0 otherwise.
    uint8_t push(uint8_t byte) {
        if (byte != 0) {
            if (len < MAX_ENCODED) buf[len++] = byte;
            else overflow = 1;
            return 0;
        }
        // delimiter
        if (len == 0 && !overflow) return 0;   // idle / resync delimiter
        c.frames++;
        uint8_t n = len;
        uint8_t over = overflow;
        reset();
        if (over) { c.bad_len++; return 0; }
        int16_t d = cobs_decode(buf, n);
        if (d < 0) { c.bad_cobs++; return 0; }
        if (d < HEADER + 2 || d > MAX_BODY) { c.bad_len++; return 0; }
        uint8_t body = (uint8_t)(d - 2);
        uint16_t want = (uint16_t)buf[body] | ((uint16_t)buf[body + 1] << 8);
        if (crc16(buf, body) != want) { c.bad_crc++; return 0; }
        if (buf[0] != PROTO_VERSION) { c.bad_version++; wrong_version = 1; return 0; }
        c.ok++;
        return body;
    }
};

// COBS in place: the n data bytes sit at buf[1..n] (buf[0] is free); afterwards buf[0..n] holds
// their COBS encoding (n + 1 bytes). For n < 254 the encoding of data byte i lands exactly where
// the byte already is (a zero becomes the next block's code), so nothing moves.
inline uint8_t cobs_encode_in_place(uint8_t* buf, uint8_t n) {
    uint8_t code_pos = 0, code = 1;
    for (uint8_t i = 1; i <= n; i++) {
        if (buf[i] == 0) {
            buf[code_pos] = code;
            code_pos = i;
            code = 1;
        } else {
            code++;
        }
    }
    buf[code_pos] = code;
    return (uint8_t)(n + 1);
}

// Builds a frame in place, with no second buffer (the firmware's deepest stack path): fb has
// room for FRAME_BUF bytes, the payload at fb[1 + HEADER ..]; header, CRC, COBS and the delimiter
// are written around it. Returns the wire length; the wire bytes are fb[0 .. length).
static const uint8_t FRAME_BUF = MAX_BODY + 2;
static const uint8_t FRAME_PAYLOAD = 1 + HEADER;   // offset of the payload in a frame buffer
inline uint8_t build_frame_in_place(uint8_t type, uint8_t seq, uint8_t* fb, uint8_t plen) {
    if (plen > MAX_PAYLOAD) plen = MAX_PAYLOAD;
    uint8_t* body = fb + 1;
    body[0] = PROTO_VERSION;
    body[1] = type;
    body[2] = seq;
    uint8_t n = HEADER + plen;
    uint16_t crc = crc16(body, n);
    body[n++] = (uint8_t)(crc & 0xFF);
    body[n++] = (uint8_t)(crc >> 8);
    uint8_t w = cobs_encode_in_place(fb, n);
    fb[w++] = 0;
    return w;
}

// Builds a frame: payload in, wire bytes (COBS + 0x00) out. Returns the wire length.
inline uint8_t build_frame(uint8_t type, uint8_t seq, const uint8_t* payload, uint8_t plen, uint8_t* wire) {
    uint8_t body[MAX_BODY];
    if (plen > MAX_PAYLOAD) plen = MAX_PAYLOAD;
    body[0] = PROTO_VERSION;
    body[1] = type;
    body[2] = seq;
    if (plen) memcpy(body + HEADER, payload, plen);
    uint8_t n = HEADER + plen;
    uint16_t crc = crc16(body, n);
    body[n++] = (uint8_t)(crc & 0xFF);
    body[n++] = (uint8_t)(crc >> 8);
    uint8_t w = cobs_encode(body, n, wire);
    wire[w++] = 0;
    return w;
}

// little-endian field helpers
inline void put_u16(uint8_t* p, uint16_t v) { p[0] = (uint8_t)v; p[1] = (uint8_t)(v >> 8); }
inline void put_u32(uint8_t* p, uint32_t v) { for (uint8_t i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i)); }
inline void put_f32(uint8_t* p, float v) { uint32_t u; memcpy(&u, &v, 4); put_u32(p, u); }
inline uint16_t get_u16(const uint8_t* p) { return (uint16_t)p[0] | ((uint16_t)p[1] << 8); }
inline uint32_t get_u32(const uint8_t* p) {
    uint32_t v = 0;
    for (uint8_t i = 0; i < 4; i++) v |= (uint32_t)p[i] << (8 * i);
    return v;
}
inline float get_f32(const uint8_t* p) { uint32_t u = get_u32(p); float v; memcpy(&v, &u, 4); return v; }
inline int16_t get_i16(const uint8_t* p) { return (int16_t)get_u16(p); }

}  // namespace tclp

#endif  // TCLPROTO_H
