// tclfleet firmware for the Arduino Uno: four TCL agents under the distributed-averaging law,
// one LED each, and a framed serial protocol (firmware/README.md).
//
// Modes
//   standalone (after reset): the four agents average their frequencies among themselves and
//     replay the paper's hardware run — random (each at its natural frequency) until 6.25 s,
//     synchronised (consensus, alpha = 0) until 12 s, then desynchronised with alpha = pi/2 —
//     and then regulate: from 18 s to 30 s a common duty offset dd = amplitude * r(t) (a small
//     built-in table, PROGMEM) through the duty channel, with the compressor lock-out on (from
//     18 s on); after 30 s each LED is back at its own duty (lock-out still on).
//   bridged (SET_MODE 1): the host (tclfleet bridge) hands the board, every control tick, the
//     fleet clock, alpha, each agent's consensus frequency and optionally a duty offset; the
//     board runs the tick, shows it on the LEDs and answers with the switch samples.
//
// Pins: TCL 0..3 -> D8..D11 (PB0..PB3, written together in one port write); D12 (PB4) is high
// while a control tick is being computed (a scope/emulator probe of the loop budget).
#include <Arduino.h>
#include <avr/pgmspace.h>
#include <avr/wdt.h>
#include <stddef.h>

#include "tclcore.h"
#include "tclproto.h"
#define SA_PROGMEM PROGMEM
#include "standalone_params.h"

static const uint8_t FW_VERSION = 2;
static const uint32_t BAUD = 115200;
static const uint8_t LED_MASK = 0x0F;   // PB0..PB3
static const uint8_t BUSY_BIT = 0x10;   // PB4
enum Mode { MODE_STANDALONE = 0, MODE_BRIDGED = 1 };

static tcl::Config cfg;
static tcl::Params agents[TCL_MAX_AGENTS];
static tcl::State states[TCL_MAX_AGENTS];
static float f_cons[SA_N];             // standalone: consensus frequencies
static uint8_t n_agents;
static uint8_t agents_set;             // bit i: agent i configured (bridged)
static uint8_t mode;
static uint32_t tick_count;
static uint8_t out_buf[2][TCL_MAX_SAMPLES];
static uint8_t cur_buf, out_j, out_active, need_compute;
static uint32_t next_us, dt_us;
static uint16_t compute_us;
static tclp::FrameReader reader;
static uint8_t reset_flags;

// SRAM budget: paint the free RAM (end of .bss .. stack) before main() runs, and count the bytes
// never touched since — 2048 minus that is the peak SRAM use, stack included.
extern uint8_t __heap_start;
static const uint8_t PAINT = 0xA5;
extern "C" void paint_stack(void) __attribute__((naked, used, section(".init3")));
extern "C" void paint_stack(void) {
    uint8_t* p = &__heap_start;
    while (p < (uint8_t*)RAMEND - 16) *p++ = PAINT;   // the 16 bytes under RAMEND hold the startup frame
}
static uint16_t sram_untouched() {
    const uint8_t* p = &__heap_start;
    uint16_t n = 0;
    while (p < (const uint8_t*)RAMEND && *p == PAINT) { p++; n++; }
    return n;
}

static void write_leds(uint8_t bits) { PORTB = (uint8_t)((PORTB & ~LED_MASK) | (bits & LED_MASK)); }

// fb: a frame buffer (tclp::FRAME_BUF bytes) with the n-byte payload at fb + tclp::FRAME_PAYLOAD;
// the frame is built and COBS-encoded in place
static void send_body(uint8_t type, uint8_t seq, uint8_t* fb, uint8_t n) {
    uint8_t w = tclp::build_frame_in_place(type, seq, fb, n);
    Serial.write(fb, w);
}

static void nack(uint8_t seq, uint8_t type, uint8_t code) {
    uint8_t b[tclp::FRAME_PAYLOAD + 2 + 3] = {0, 0, 0, 0, type, code};
    send_body(tclp::MSG_NACK, seq, b, 2);
}

static void ack(uint8_t seq, uint8_t type) {
    uint8_t b[tclp::FRAME_PAYLOAD + 1 + 3] = {0, 0, 0, 0, type};
    send_body(tclp::MSG_ACK, seq, b, 1);
}

// the duty channel's command: an int16 of 1e-4 duty, DUTY_NONE = own duty (set_duty(None))
static void command_duty(uint8_t a, int16_t q, const tcl::Config& c) {
    if (q == tclp::DUTY_NONE)
        tcl::release_duty(agents[a], states[a], c);
    else
        tcl::set_duty(agents[a], states[a], (float)q * tclp::DUTY_LSB, c);
}

// duty in force as f32, NaN when unregulated (own d)
static void put_duty(uint8_t* p, float duty) {
    if (duty < 0)
        tclp::put_u32(p, 0x7FC00000UL);
    else
        tclp::put_f32(p, duty);
}

// A frame completed while a standalone tick was being computed (its length; 0: none): handled by
// the loop right after the tick. Until then no byte is read into the frame reader.
static uint8_t pending_frame;

// Between the agents of a standalone tick: move received bytes from the UART's 64-byte ring into
// the frame reader, so a tick never holds the receiver off for more than one agent (~1.1 ms,
// 13 bytes at 115200 baud) — a host that sends a long frame meanwhile loses nothing. Stops at a
// complete frame (or one of another version, to be NACKed): the reader's buffer holds its body.
static void service_serial() {
    while (!pending_frame && !reader.wrong_version && Serial.available() > 0) {
        uint8_t n = reader.push((uint8_t)Serial.read());
        if (n) pending_frame = n;
    }
}

// one control tick of all agents into out_buf[b] (tcl::da_tick, agent by agent); D12 high meanwhile
static void compute_tick(uint8_t b, float t, float alpha, bool service) {
    PORTB |= BUSY_BIT;
    uint32_t t0 = micros();
    uint8_t* out = out_buf[b];
    for (uint8_t j = 0; j < cfg.m; j++) out[j] = 0;
    for (uint8_t a = 0; a < n_agents; a++) {
        uint16_t bits = tcl::da_tick_one(agents[a], states[a], t, alpha, cfg, 0);
        for (uint8_t j = 0; j < cfg.m; j++)
            if (bits & (1u << j)) out[j] |= (uint8_t)(1u << a);
        if (service) service_serial();
    }
    uint32_t us = micros() - t0;
    compute_us = us > 0xFFFF ? 0xFFFF : (uint16_t)us;
    PORTB &= (uint8_t)~BUSY_BIT;
    tick_count++;
}

// the next standalone tick: the schedule of the paper's hardware run
static void standalone_tick(uint8_t b) {
    uint32_t i = tick_count;
    float t = (float)i * cfg.h();
    float alpha = i >= SA_DESYNC_TICK ? SA_ALPHA_DESYNC : 0.0f;
    if (i >= SA_CONSENSUS_TICK) {
        tcl::complete_graph_step(f_cons, SA_N, SA_W, cfg.h());
    } else {
        for (uint8_t a = 0; a < SA_N; a++) f_cons[a] = agents[a].f_nat;
    }
    for (uint8_t a = 0; a < SA_N; a++) states[a].f = f_cons[a];
    if (i >= SA_REG_TICK) {       // regulation: lock-out on, common duty offset from the table
        cfg.min_on = SA_MIN_ON;
        cfg.min_off = SA_MIN_OFF;
        if (i < SA_REG_END_TICK) {
            int8_t r = (int8_t)pgm_read_byte(&SA_REG_R[(i - SA_REG_TICK) / SA_REG_SEG_TICKS]);
            float dd = SA_REG_AMPLITUDE * ((float)r * 0.01f);
            for (uint8_t a = 0; a < SA_N; a++) tcl::set_duty(agents[a], states[a], dd, cfg);
        } else {
            for (uint8_t a = 0; a < SA_N; a++) tcl::release_duty(agents[a], states[a], cfg);
        }
    }
    compute_tick(b, t, alpha, true);
}

// SRAM: the helpers that hold big locals are kept out of line, so that their frames are gone
// before the control tick (the deepest call chain) runs
// agent a from its physical parameters (standalone table or SET_AGENT; one copy of the code)
static void __attribute__((noinline)) set_agent(uint8_t a, const float* v, int16_t k, float T0, float theta0) {
    tcl::make_params(agents[a], v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], k, cfg.dt);
    tcl::init_state(states[a], T0, theta0, v[7]);
}

static_assert(offsetof(StandaloneTcl, f_nat) == 7 * sizeof(float), "P..f_nat: 8 consecutive floats");

static void __attribute__((noinline)) load_standalone_agent(uint8_t a) {
    const StandaloneTcl* p = &SA_TCLS[a];
    float v[8];
    memcpy_P(v, &p->P, sizeof(v));
    set_agent(a, v, (int16_t)pgm_read_word(&p->k), pgm_read_float(&p->T0), pgm_read_float(&p->theta0));
}

static void __attribute__((noinline)) load_standalone_config() {
    cfg = tcl::Config();          // lock-out off until the regulation phase, eq. (11) frequency
    cfg.arc_edges = SA_ARC_EDGES;
    cfg.dt = SA_DT;
    cfg.m = SA_M;
    cfg.phase_mode = SA_PHASE_MODE;
    cfg.lock_gain = SA_LOCK_GAIN;
    cfg.max_rate_dev = SA_MAX_RATE_DEV;
    cfg.guard = SA_GUARD;
    cfg.guard_margin = SA_GUARD_MARGIN;
    n_agents = SA_N;
    for (uint8_t a = 0; a < SA_N; a++) load_standalone_agent(a);
    agents_set = (uint8_t)((1u << SA_N) - 1);
    dt_us = (uint32_t)(cfg.dt * 1e6f + 0.5f);
}

static void load_standalone() {
    load_standalone_config();
    tick_count = 0;
    mode = MODE_STANDALONE;
    standalone_tick(0);
    standalone_tick(1);
    cur_buf = 0;
    out_j = 0;
    out_active = 1;
    need_compute = 0;
    next_us = micros();
}

static bool finite_pos(float x) { return x > 0 && x < 1e30f; }

static void bad_arg(uint8_t seq, uint8_t type) {
    reader.c.bad_arg++;
    nack(seq, type, tclp::NACK_BAD_ARG);
}

// The handlers; answers are built in place in a MAX_BODY buffer. SRAM: the control tick is the
// deepest call chain (compute_tick → da_tick_one → libm, plus an interrupt), so no answer buffer
// and no frame of handle_frame is live while it runs: the frames that tick (TICK, TICK_ONE,
// SET_MODE standalone) are run by run_action after handle_frame has returned, and their answers
// are built by out-of-line functions after the tick.

static inline void reply_pong(uint8_t seq) {
    uint8_t rb[tclp::FRAME_BUF];
    uint8_t* r = rb + tclp::FRAME_PAYLOAD;
    r[0] = tclp::PROTO_VERSION;
    r[1] = FW_VERSION;
    r[2] = mode;
    r[3] = n_agents;
    r[4] = TCL_MAX_AGENTS;
    r[5] = TCL_MAX_SAMPLES;
    tclp::put_u32(r + 6, tick_count);
    tclp::put_u32(r + 10, millis());
    send_body(tclp::MSG_PONG, seq, rb, 14);
}

static inline void reply_stats(uint8_t seq) {
    uint8_t rb[tclp::FRAME_BUF];
    uint8_t* r = rb + tclp::FRAME_PAYLOAD;
    const uint32_t* c = &reader.c.frames;
    for (uint8_t i = 0; i < tclp::N_COUNTERS; i++) tclp::put_u32(r + 4 * i, c[i]);
    tclp::put_u16(r + 4 * tclp::N_COUNTERS, compute_us);
    tclp::put_u16(r + 4 * tclp::N_COUNTERS + 2, sram_untouched());
    send_body(tclp::MSG_STATS, seq, rb, 4 * tclp::N_COUNTERS + 4);
}

// CONFIG: dt f32, m u8, phase_mode u8, lock_gain f32, max_rate_dev f32, guard u8, guard_margin f32,
// n_agents u8, min_on u16, min_off u16 (samples), arc_edges u8, arc_anchor u8, cycle_factor f32 (30 B)
static inline void on_config(uint8_t seq, const uint8_t* p) {
    const uint8_t type = tclp::MSG_CONFIG;
    if (mode != MODE_BRIDGED) { nack(seq, type, tclp::NACK_BAD_STATE); return; }
    tcl::Config c;
    c.dt = tclp::get_f32(p);
    c.m = p[4];
    c.phase_mode = p[5];
    c.lock_gain = tclp::get_f32(p + 6);
    c.max_rate_dev = tclp::get_f32(p + 10);
    c.guard = p[14];
    c.guard_margin = tclp::get_f32(p + 15);
    uint8_t na = p[19];
    c.min_on = tclp::get_u16(p + 20);
    c.min_off = tclp::get_u16(p + 22);
    c.arc_edges = p[24];
    c.arc_anchor = p[25];
    c.cycle_factor = tclp::get_f32(p + 26);
    float kh = c.lock_gain * c.dt * (float)c.m;
    if (!finite_pos(c.dt) || c.m < 1 || c.m > TCL_MAX_SAMPLES || c.phase_mode > 1 || !(kh >= 0 && kh <= 1) ||
        !(c.max_rate_dev >= 0 && c.max_rate_dev < 1) || c.guard > 1 || !(c.guard_margin >= 0 && c.guard_margin < 1e30f) ||
        na < 1 || na > TCL_MAX_AGENTS || c.arc_edges > 1 || c.arc_anchor > 1 || !(c.cycle_factor >= 1 && c.cycle_factor <= 3)) {
        bad_arg(seq, type);
        return;
    }
    cfg = c;
    n_agents = na;
    agents_set = 0;
    tick_count = 0;
    out_active = 0;
    dt_us = (uint32_t)(cfg.dt * 1e6f + 0.5f);
    ack(seq, type);
}

// SET_AGENT: idx u8, P R C Ta Ts delta d f_nat f32×8, k i16, T0 f32, theta0 f32 (43 B)
static inline void on_set_agent(uint8_t seq, const uint8_t* p) {
    const uint8_t type = tclp::MSG_SET_AGENT;
    if (mode != MODE_BRIDGED) { nack(seq, type, tclp::NACK_BAD_STATE); return; }
    uint8_t idx = p[0];
    float v[8];
    for (uint8_t i = 0; i < 8; i++) v[i] = tclp::get_f32(p + 1 + 4 * i);
    int16_t k = tclp::get_i16(p + 33);
    float T0 = tclp::get_f32(p + 35), th0 = tclp::get_f32(p + 39);
    // P, R, C > 0; d in (0, 1); f_nat > 0; temperatures finite
    bool ok = idx < n_agents && finite_pos(v[0]) && finite_pos(v[1]) && finite_pos(v[2]) && v[6] > 0 && v[6] < 1 &&
              finite_pos(v[7]) && v[3] > -1e6f && v[3] < 1e6f && v[4] > -1e6f && v[4] < 1e6f && v[5] >= 0 &&
              v[5] < 1e6f && T0 > -1e6f && T0 < 1e6f && th0 > -1e6f && th0 < 1e6f;
    if (!ok) {
        bad_arg(seq, type);
        return;
    }
    set_agent(idx, v, k, T0, th0);
    agents_set |= (uint8_t)(1u << idx);
    ack(seq, type);
}

// TICK_RESULT: tick_count u32, compute_us u16, m u8, samples[m] u8, n u8, lockouts[n] u16
static void __attribute__((noinline)) reply_tick(uint8_t seq) {
    uint8_t rb[tclp::FRAME_BUF];
    uint8_t* r = rb + tclp::FRAME_PAYLOAD;
    tclp::put_u32(r, tick_count);
    tclp::put_u16(r + 4, compute_us);
    r[6] = cfg.m;
    memcpy(r + 7, out_buf[0], cfg.m);
    uint8_t* q = r + 7 + cfg.m;
    *q++ = n_agents;
    for (uint8_t a = 0; a < n_agents; a++, q += 2) tclp::put_u16(q, states[a].lockouts);
    send_body(tclp::MSG_TICK_RESULT, seq, rb, (uint8_t)(q - r));
}

// TICK: t f32, alpha f32, flags u8, n u8, f[n] f32, dd[n] i16 (only with flag bit 1); length checked
static inline void on_tick(uint8_t seq, const uint8_t* p) {
    const uint8_t type = tclp::MSG_TICK;
    uint8_t flags = p[8], nf = p[9];
    uint8_t duty = flags & 2;
    if (mode != MODE_BRIDGED || agents_set != (uint8_t)((1u << n_agents) - 1)) {
        nack(seq, type, tclp::NACK_BAD_STATE);
        return;
    }
    if ((nf != 0 && nf != n_agents) || (duty && nf == 0)) {
        bad_arg(seq, type);
        return;
    }
    float t = tclp::get_f32(p), alpha = tclp::get_f32(p + 4);
    bool ok = t > -1e9f && t < 1e9f && alpha > -1e3f && alpha < 1e3f;
    for (uint8_t a = 0; a < nf && ok; a++) {
        float f = tclp::get_f32(p + 10 + 4 * a);
        ok = finite_pos(f) && f < 1e4f;
    }
    if (!ok) {
        bad_arg(seq, type);
        return;
    }
    for (uint8_t a = 0; a < nf; a++) states[a].f = tclp::get_f32(p + 10 + 4 * a);
    const uint8_t* dq = p + 10 + 4 * nf;
    for (uint8_t a = 0; a < n_agents; a++) command_duty(a, duty ? tclp::get_i16(dq + 2 * a) : tclp::DUTY_NONE, cfg);
    compute_tick(0, t, alpha, false);
    reply_tick(seq);
    if (!(flags & 1)) {   // flag bit 0: do not show on the LEDs
        cur_buf = 0;
        out_j = 0;
        out_active = 1;
        next_us = micros();
    }
}

// TICK_ONE_RESULT: idx u8, tick_count u32, m u8, bits u16 (bit j = sample j), T f32, theta f32, s u8,
// guard i8, overrides u16, lockouts u16, held u32, duty f32 (NaN: own d)
static void __attribute__((noinline)) reply_tick_one(uint8_t seq, uint8_t idx, uint16_t bits) {
    uint8_t rb[tclp::FRAME_BUF];
    uint8_t* r = rb + tclp::FRAME_PAYLOAD;
    const tcl::State& st = states[idx];
    r[0] = idx;
    tclp::put_u32(r + 1, tick_count);
    r[5] = cfg.m;
    tclp::put_u16(r + 6, bits);
    tclp::put_f32(r + 8, st.T);
    tclp::put_f32(r + 12, st.theta);
    r[16] = st.s;
    r[17] = (uint8_t)st.guard;
    tclp::put_u16(r + 18, st.overrides);
    tclp::put_u16(r + 20, st.lockouts);
    tclp::put_u32(r + 22, st.held);
    put_duty(r + 26, st.duty);
    send_body(tclp::MSG_TICK_ONE_RESULT, seq, rb, 30);
}

// TICK_ONE: idx u8, mode u8 (0 law, 1 free, 2 thermostat), flags u8, k i16, t f32, alpha f32, f f32,
// dd i16 (19 B)
static inline void on_tick_one(uint8_t seq, const uint8_t* p) {
    const uint8_t type = tclp::MSG_TICK_ONE;
    uint8_t idx = p[0], am = p[1], flags = p[2];
    if (mode != MODE_BRIDGED || idx >= n_agents || !(agents_set & (1u << idx))) {
        nack(seq, type, tclp::NACK_BAD_STATE);
        return;
    }
    float t = tclp::get_f32(p + 5), alpha = tclp::get_f32(p + 9), f = tclp::get_f32(p + 13);
    if (am > 2 || !(t > -1e9f && t < 1e9f && alpha > -1e3f && alpha < 1e3f && finite_pos(f) && f < 1e4f)) {
        bad_arg(seq, type);
        return;
    }
    tcl::Params& ag = agents[idx];
    tcl::State& st = states[idx];
    ag.k = tclp::get_i16(p + 3);
    int16_t dq = tclp::get_i16(p + 17);
    PORTB |= BUSY_BIT;
    uint16_t bits;
    if (am == 2) {          // thermostat: the duty channel does not apply
        bits = tcl::hysteresis_tick_one(ag, st, cfg, 0);
    } else if (am == 1) {   // free: natural frequency, phase lock off (LawRunner.cfg_free); lock-out kept
        float gain = cfg.lock_gain, cf = cfg.cycle_factor;   // (changed in place: no Config copy on the stack)
        cfg.lock_gain = 0;
        cfg.cycle_factor = 1;
        st.f = ag.f_nat;
        command_duty(idx, dq, cfg);
        bits = tcl::da_tick_one(ag, st, t, 0, cfg, 0);
        cfg.lock_gain = gain;
        cfg.cycle_factor = cf;
    } else {
        st.f = f;
        command_duty(idx, dq, cfg);
        bits = tcl::da_tick_one(ag, st, t, alpha, cfg, 0);
    }
    PORTB &= (uint8_t)~BUSY_BIT;
    tick_count++;
    reply_tick_one(seq, idx, bits);
    if (idx < 4 && !(flags & 1)) {   // show this agent's samples on its LED
        for (uint8_t j = 0; j < cfg.m; j++) {
            uint8_t m = (uint8_t)(1u << idx);
            out_buf[0][j] = (uint8_t)((out_buf[0][j] & ~m) | (((bits >> j) & 1) ? m : 0));
        }
        cur_buf = 0;
        out_j = 0;
        out_active = 1;
        next_us = micros();
    }
}

// AGENT: idx u8, T f32, theta f32, f f32, s u8, guard i8, overrides u16, duty f32 (NaN: own d), arc f32,
// held u32, lockouts u16
static inline void reply_agent(uint8_t seq, uint8_t idx) {
    if (idx >= n_agents) {
        bad_arg(seq, tclp::MSG_GET_AGENT);
        return;
    }
    uint8_t rb[tclp::FRAME_BUF];
    uint8_t* r = rb + tclp::FRAME_PAYLOAD;
    const tcl::State& s = states[idx];
    r[0] = idx;
    tclp::put_f32(r + 1, s.T);
    tclp::put_f32(r + 5, s.theta);
    tclp::put_f32(r + 9, s.f);
    r[13] = s.s;
    r[14] = (uint8_t)s.guard;
    tclp::put_u16(r + 15, s.overrides);
    put_duty(r + 17, s.duty);
    tclp::put_f32(r + 21, s.arc);
    tclp::put_u32(r + 25, s.held);
    tclp::put_u16(r + 29, s.lockouts);
    send_body(tclp::MSG_AGENT, seq, rb, 31);
}

enum Action { ACT_NONE = 0, ACT_TICK, ACT_TICK_ONE, ACT_STANDALONE };

// TICK and TICK_ONE, after handle_frame returned (body still in reader.buf); SET_MODE standalone
// is run by the loop itself (one frame less under its two ticks).
static void __attribute__((noinline)) run_action(uint8_t act) {
    const uint8_t* b = reader.buf;
    uint8_t seq = b[2];
    if (act == ACT_TICK) {
        on_tick(seq, b + tclp::HEADER);
    } else if (act == ACT_TICK_ONE) {
        on_tick_one(seq, b + tclp::HEADER);
    }
}

// One valid frame (body in reader.buf, n bytes without the CRC). Answers it, or returns the action
// that will (a control tick). The handlers copy what they need from the body before anything can
// read more bytes into the buffer.
static uint8_t __attribute__((noinline)) handle_frame(uint8_t n) {
    const uint8_t* b = reader.buf;
    uint8_t type = b[1], seq = b[2];
    const uint8_t* p = b + tclp::HEADER;
    uint8_t len = (uint8_t)(n - tclp::HEADER);
    switch (type) {
    case tclp::MSG_PING:
        if (len != 0) break;
        reply_pong(seq);
        return ACT_NONE;
    case tclp::MSG_GET_STATS:
        if (len != 0) break;
        reply_stats(seq);
        return ACT_NONE;
    case tclp::MSG_RESET_STATS:
        if (len != 0) break;
        memset(&reader.c, 0, sizeof(reader.c));
        ack(seq, type);
        return ACT_NONE;
    case tclp::MSG_SET_MODE: {
        if (len != 1) break;
        uint8_t m = p[0];
        if (m == MODE_STANDALONE) {
            return ACT_STANDALONE;
        } else if (m == MODE_BRIDGED) {
            mode = MODE_BRIDGED;
            out_active = 0;
            need_compute = 0;
            tick_count = 0;
            write_leds(0);
        } else {
            bad_arg(seq, type);
            return ACT_NONE;
        }
        ack(seq, type);
        return ACT_NONE;
    }
    case tclp::MSG_CONFIG:
        if (len != 30) break;
        on_config(seq, p);
        return ACT_NONE;
    case tclp::MSG_SET_AGENT:
        if (len != 43) break;
        on_set_agent(seq, p);
        return ACT_NONE;
    case tclp::MSG_TICK:
        // 10 + n·4 bytes, or 10 + n·6 with the duty flag (bit 1)
        if (len < 10 || (uint16_t)len != 10u + (uint16_t)p[9] * ((p[8] & 2) ? 6u : 4u)) break;
        return ACT_TICK;
    case tclp::MSG_TICK_ONE:
        if (len != 19) break;
        return ACT_TICK_ONE;
    case tclp::MSG_GET_AGENT:
        if (len != 1) break;
        reply_agent(seq, p[0]);
        return ACT_NONE;
    default:
        reader.c.bad_type++;
        nack(seq, type, tclp::NACK_BAD_TYPE);
        return ACT_NONE;
    }
    // a known type with a payload of the wrong length
    reader.c.bad_arg++;
    nack(seq, type, tclp::NACK_BAD_LENGTH);
    return ACT_NONE;
}

void setup() {
    reset_flags = MCUSR;
    MCUSR = 0;
    wdt_disable();
    DDRB |= LED_MASK | BUSY_BIT;
    write_leds(0);
    Serial.begin(BAUD);
    Serial.write((uint8_t)0);   // a delimiter first: ends whatever partial frame the host holds
    uint8_t hello[tclp::FRAME_PAYLOAD + 4 + 3] = {0, 0, 0, 0, tclp::PROTO_VERSION, FW_VERSION, MODE_STANDALONE, reset_flags};
    send_body(tclp::MSG_HELLO, 0, hello, 4);
    load_standalone();
    wdt_enable(WDTO_500MS);   // a hung loop resets the board (the bridge sees a new HELLO)
}

void loop() {
    wdt_reset();
    // bounded work per pass: at most one serial buffer's worth of bytes (and the frame that
    // completed during the last standalone tick, if any)
    for (uint8_t i = 0; i < 64; i++) {
        if (!pending_frame && !reader.wrong_version) {
            if (Serial.available() <= 0) break;
            pending_frame = reader.push((uint8_t)Serial.read());
        }
        if (pending_frame) {
            uint8_t n = pending_frame;
            pending_frame = 0;
            uint8_t act = handle_frame(n);
            if (act == ACT_STANDALONE) {
                uint8_t seq = reader.buf[2];
                load_standalone();
                ack(seq, tclp::MSG_SET_MODE);
            } else if (act) {
                run_action(act);
            }
        } else if (reader.wrong_version) {   // CRC-valid, other protocol version: counted, answered
            reader.wrong_version = 0;
            nack(reader.buf[2], reader.buf[1], tclp::NACK_BAD_VERSION);
        }
    }
    if (out_active && (int32_t)(micros() - next_us) >= 0) {
        write_leds(out_buf[cur_buf][out_j]);
        next_us += dt_us;
        if (++out_j >= cfg.m) {
            out_j = 0;
            if (mode == MODE_STANDALONE) {
                cur_buf ^= 1;           // the next tick was computed in advance
                need_compute = 1;
            } else {
                out_active = 0;         // bridged: hold the last sample until the next TICK
            }
        }
    }
    if (need_compute && mode == MODE_STANDALONE) {
        need_compute = 0;
        standalone_tick((uint8_t)(cur_buf ^ 1));
    }
}
