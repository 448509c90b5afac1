// Host unit tests of firmware/lib/tclcore (built with g++ and run by tests/firmware and by
// `pio test -e native`). Exit code 0 when every check passes; each failure is printed.
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "tclcore.h"
#include "tclproto.h"

static int failures = 0, checks = 0;
#define CHECK(cond)                                                        \
    do {                                                                   \
        checks++;                                                          \
        if (!(cond)) {                                                     \
            failures++;                                                    \
            printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);         \
        }                                                                  \
    } while (0)
#define NEAR(a, b, tol) CHECK(fabs((double)(a) - (double)(b)) <= (tol))

using namespace tcl;

static void test_angles() {
    NEAR(wrap_angle(0), 0, 1e-6);
    NEAR(wrap_angle(3 * K_PI / 2), -K_PI / 2, 1e-5);
    NEAR(wrap_angle(-3 * K_PI / 2), K_PI / 2, 1e-5);
    for (int i = -200; i <= 200; i++) {
        real x = (real)i * (real)0.37;
        real w = wrap_angle(x);
        CHECK(w >= -K_PI && w < K_PI);
        real r = fmod_floor(x, K_TWO_PI);
        CHECK(r >= 0 && r < K_TWO_PI);
        NEAR(sin(w), sin(x), 1e-4);
    }
}

static void test_switching() {
    // ON fraction of Θ[sin θ − s0] over a uniform phase grid equals d
    const real ds[] = {(real)0.1, (real)0.422, (real)0.5, (real)0.75};
    for (unsigned q = 0; q < sizeof(ds) / sizeof(ds[0]); q++) {
        real s0 = duty_bias(ds[q]);
        NEAR(s0, cos(K_PI * ds[q]), 1e-6);
        long on = 0, N = 100000;
        for (long i = 0; i < N; i++) on += phase_switch(K_TWO_PI * (real)i / (real)N, s0);
        NEAR((double)on / N, ds[q], 1e-3);
    }
    CHECK(phase_switch(K_PI / 2, duty_bias((real)0.3)) == 1);
    CHECK(phase_switch(3 * K_PI / 2, duty_bias((real)0.3)) == 0);
    // the lock: rate clipped to ±ρ 2πf, zero correction on the slot
    NEAR(locked_phase_rate(0, 1, 0, 0, 0, 4, (real)0.5), K_TWO_PI, 1e-5);
    NEAR(locked_phase_rate(0, 1, 0, 1, K_PI / 2, 100, (real)0.5), K_TWO_PI * 1.5, 1e-4);
    NEAR(locked_phase_rate(K_PI / 2, 1, 0, 0, 0, 100, (real)0.5), K_TWO_PI * 0.5, 1e-4);
    NEAR(locked_phase_rate(0, 1, 0, 1, (real)0.1, 2, (real)0.5), K_TWO_PI + (real)0.2, 1e-5);
}

static void test_thermal() {
    // exact exponential: two half steps equal one full step; ON drives towards Ta − P R
    Params p;
    make_params(p, (real)1.66, (real)2.0, (real)0.5, 32, 27, 3, (real)0.45, (real)0.003, 0, 1);
    NEAR(p.Tmin, 25.5, 1e-6);
    NEAR(p.Tmax, 28.5, 1e-6);
    NEAR(p.Teq_on, 32 - 1.66 * 2.0, 1e-4);
    NEAR(p.decay, exp(-1.0 / 3600.0), 1e-7);
    NEAR(time_constant(2, (real)0.5), 3600, 1e-3);
    // guard: engages beyond the margin, holds until back inside the band, counts once
    State st;
    init_state(st, 29.2, 0, (real)0.003);
    CHECK(guard_update(st, p, (real)0.5) == 1);
    CHECK(st.guard == GUARD_FORCE_ON);
    st.T = (real)28.9;
    CHECK(guard_update(st, p, (real)0.5) == 0);
    CHECK(st.guard == GUARD_FORCE_ON);
    st.T = (real)28.4;
    guard_update(st, p, (real)0.5);
    CHECK(st.guard == GUARD_FREE);
    st.T = (real)24.9;
    CHECK(guard_update(st, p, (real)0.5) == 1);
    CHECK(st.guard == GUARD_FORCE_OFF);
    CHECK(apply_guard(1, GUARD_FORCE_OFF) == 0);
    CHECK(apply_guard(0, GUARD_FORCE_ON) == 1);
    CHECK(apply_guard(1, GUARD_FREE) == 1);
}

static void test_tick() {
    Config cfg;
    cfg.dt = (real)0.01;
    cfg.m = 5;
    cfg.phase_mode = PHASE_LOCKED;
    cfg.lock_gain = 4;
    cfg.max_rate_dev = (real)0.5;
    cfg.guard = 1;
    cfg.guard_margin = (real)0.5;
    Params p;
    make_params(p, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.5, 1, 0, cfg.dt);
    State st;
    init_state(st, 24, 0, 1);
    // on its slot at t=0 the phase advances at exactly 2π f
    uint8_t s[TCL_MAX_SAMPLES];
    real T0 = st.T;
    uint16_t bits = da_tick_one(p, st, 0, 0, cfg, s);
    NEAR(st.theta, K_TWO_PI * 1 * 0.05, 1e-5);
    CHECK(bits == 0x1F);  // sin θ >= cos(π/2) = 0 on the first quarter period: all ON
    for (int j = 0; j < 5; j++) CHECK(s[j] == 1);
    CHECK(st.T < T0);     // cooling
    // one sample per tick, a 1 Hz 50 % signal over many ticks: ON fraction 0.5
    long on = 0, total = 0;
    for (int q = 1; q < 2000; q++) {
        da_tick_one(p, st, (real)q * cfg.h(), 0, cfg, s);
        for (int j = 0; j < 5; j++) on += s[j];
        total += 5;
    }
    NEAR((double)on / total, 0.5, 0.02);
    // absolute mode puts the phase on the slot
    cfg.phase_mode = PHASE_ABSOLUTE;
    p.k = 1;
    da_tick_one(p, st, (real)0.3, K_PI / 2, cfg, s);
    NEAR(st.theta, fmod_floor(K_TWO_PI * 0.3 + K_PI / 2 + K_TWO_PI * 0.05, K_TWO_PI), 1e-4);
}

static Config led_config() {
    Config cfg;
    cfg.dt = (real)0.01;
    cfg.m = 5;
    cfg.phase_mode = PHASE_LOCKED;
    cfg.lock_gain = 4;
    cfg.max_rate_dev = (real)0.5;
    cfg.guard = 0;
    cfg.guard_margin = (real)0.5;
    return cfg;
}

// shortest ON/OFF run between two switches of a sample sequence (runs before the first switch
// and after the last one are not whole runs)
static int shortest_run(const uint8_t* s, int n) {
    int last = -1, shortest = 1 << 30;
    for (int j = 1; j < n; j++) {
        if (s[j] == s[j - 1]) continue;
        if (last >= 0 && j - last < shortest) shortest = j - last;
        last = j;
    }
    return shortest;
}

static void test_lockout_under_chattering_duty() {
    // a duty command that flips between its extremes every tick, both arc modes: the switch
    // never leaves a state younger than min_on / min_off, and the lock-out is counted
    static uint8_t seq[4000];
    for (uint8_t edges = 0; edges < 2; edges++) {
        for (uint16_t lock = 7; lock <= 20; lock += 13) {
            Config cfg = led_config();
            cfg.min_on = lock;
            cfg.min_off = (uint16_t)(lock + 3);
            cfg.arc_edges = edges;
            Params p;
            make_params(p, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.5, 1, 0, cfg.dt);
            State st;
            init_state(st, 24, (real)1.0, 1);
            int n = 0;
            uint8_t s[TCL_MAX_SAMPLES];
            for (int q = 0; q < 800; q++) {
                set_duty(p, st, (q % 2) ? (real)0.45 : (real)-0.45, cfg);   // clipped to the limits
                da_tick_one(p, st, (real)q * cfg.h(), 0, cfg, s);
                for (int j = 0; j < cfg.m; j++) seq[n++] = s[j];
                CHECK(st.arc >= 0 && st.arc < K_TWO_PI);
            }
            int shortest = 1 << 30, last = -1;
            for (int j = 1; j < n; j++) {   // per state: ON runs >= min_on, OFF runs >= min_off
                if (seq[j] == seq[j - 1]) continue;
                if (last >= 0) {
                    int need = seq[j - 1] ? cfg.min_on : cfg.min_off;
                    CHECK(j - last >= need);
                    if (j - last < shortest) shortest = j - last;
                }
                last = j;
            }
            CHECK(shortest < 1 << 30);        // it did switch
            CHECK(st.lockouts > 0);           // and the chatter asked for switches the lock-out refused
            CHECK(st.held >= 1 && st.held < 4000);
        }
    }
    // without the lock-out the same chatter does produce shorter runs (the test has teeth)
    Config cfg = led_config();
    Params p;
    make_params(p, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.5, 1, 0, cfg.dt);
    State st;
    init_state(st, 24, (real)1.0, 1);
    int n = 0;
    uint8_t s[TCL_MAX_SAMPLES];
    for (int q = 0; q < 800; q++) {
        set_duty(p, st, (q % 2) ? (real)0.45 : (real)-0.45, cfg);
        da_tick_one(p, st, (real)q * cfg.h(), 0, cfg, s);
        for (int j = 0; j < cfg.m; j++) seq[n++] = s[j];
    }
    CHECK(shortest_run(seq, n) < 7);
    CHECK(st.lockouts == 0);
}

static void test_held_counter() {
    Config cfg = led_config();
    cfg.min_on = cfg.min_off = 20;
    Params p;
    make_params(p, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.5, 1, 0, cfg.dt);
    State st;
    init_state(st, 24, (real)(1.5 * K_PI), 1);   // deep in the OFF arc: no switch this tick
    CHECK(st.held == HELD_LONG);
    da_tick_one(p, st, 0, 0, cfg, 0);
    CHECK(st.s == 0 && st.held == HELD_LONG);     // saturated, never wraps
    // "held since forever" never blocks the first switch
    init_state(st, 24, (real)(K_PI / 2), 1);
    uint16_t bits = da_tick_one(p, st, 0, 0, cfg, 0);
    CHECK(bits == 0x1F && st.held == 5 && st.lockouts == 0);
}

static void test_set_duty_clipping() {
    Config cfg = led_config();     // ρ = 0.5, dt = 10 ms
    cfg.min_on = cfg.min_off = 20; // 0.2 s: d_min = 1.1 · 1 · 1.5 · 0.2 = 0.33, d_max = 0.67 at 1 Hz
    Params p;
    make_params(p, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.5, 1, 0, cfg.dt);
    State st;
    init_state(st, 24, 0, 1);
    set_duty(p, st, (real)0.1, cfg);
    NEAR(st.duty, 0.6, 1e-6);
    set_duty(p, st, (real)0.5, cfg);
    NEAR(st.duty, 1 - 1.1 * 1.5 * 0.2, 1e-6);
    set_duty(p, st, (real)-0.5, cfg);
    NEAR(st.duty, 1.1 * 1.5 * 0.2, 1e-6);
    // the limits follow the consensus frequency in force and the cycle factor
    st.f = (real)1.2;
    cfg.cycle_factor = (real)1.25;
    set_duty(p, st, (real)-0.5, cfg);
    NEAR(st.duty, 1.1 * 1.2 * 1.25 * 1.5 * 0.2, 1e-6);
    // limits that cross: np.clip's order, the upper one wins
    st.f = 2;
    cfg.cycle_factor = 1;
    set_duty(p, st, 0, cfg);       // d_min = 0.66, d_max = 0.34
    NEAR(st.duty, 1 - 1.1 * 2 * 1.5 * 0.2, 1e-6);
    // no lock-out: only the 1e-3 margins
    cfg.min_on = cfg.min_off = 0;
    st.f = 1;
    set_duty(p, st, 2, cfg);
    NEAR(st.duty, 1 - 1e-3, 1e-7);
    set_duty(p, st, -2, cfg);
    NEAR(st.duty, 1e-3, 1e-7);
    // the ON fraction of the law follows the commanded duty
    init_state(st, 24, 0, 1);
    set_duty(p, st, (real)0.2, cfg);
    long on = 0, total = 0;
    uint8_t s[TCL_MAX_SAMPLES];
    for (int q = 0; q < 2000; q++) {
        da_tick_one(p, st, (real)q * cfg.h(), 0, cfg, s);
        for (int j = 0; j < cfg.m; j++) on += s[j];
        total += cfg.m;
    }
    NEAR((double)on / total, 0.7, 0.02);
}

// start and end of the ON arc of Θ[sin(θ − arc) − cos(π d')] on a fine phase grid, rad
static void on_arc(real duty, real arc, double& start, double& end) {
    const int N = 36000;
    start = end = -1;
    real s0 = duty_bias(duty);
    for (int i = 0; i < N; i++) {
        real th0 = K_TWO_PI * (real)i / (real)N, th1 = K_TWO_PI * (real)((i + 1) % N) / (real)N;
        real a0 = th0 - arc, a1 = th1 - arc;
        if (a0 < 0) a0 += K_TWO_PI;
        if (a1 < 0) a1 += K_TWO_PI;
        uint8_t s_a = phase_switch(a0, s0), s_b = phase_switch(a1, s0);
        if (!s_a && s_b) start = 2 * M_PI * (i + 1) / N;
        if (s_a && !s_b) end = 2 * M_PI * (i + 1) / N;
    }
}

static double ang_diff(double a, double b) {
    double d = fmod(a - b + 3 * M_PI, 2 * M_PI) - M_PI;
    return fabs(d);
}

static void test_retreat_arc() {
    Config cfg = led_config();
    Params p;
    make_params(p, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.5, 1, 0, cfg.dt);
    State st;
    init_state(st, 24, 0, 1);
    release_duty(p, st, cfg);                 // never regulated: nothing moves
    CHECK(st.duty < 0 && st.arc == 0);
    set_duty(p, st, 0, cfg);                  // own duty through the channel: the arc stays
    NEAR(st.duty, 0.5, 1e-7);
    CHECK(st.arc == 0);
    double s0, e0, s1, e1;
    on_arc(st.duty, st.arc, s0, e0);
    // wider: starts earlier, ends where it did; the centre moves back by π Δd (wrapped)
    set_duty(p, st, (real)0.1, cfg);
    NEAR(st.arc, 2 * M_PI - 0.1 * M_PI, 1e-5);
    on_arc(st.duty, st.arc, s1, e1);
    CHECK(ang_diff(e1, e0) < 1e-3);
    CHECK(ang_diff(s1, s0 - 0.2 * M_PI) < 1e-3);
    // narrower (0.6 → 0.4): starts where it did, ends earlier
    set_duty(p, st, (real)-0.1, cfg);
    NEAR(st.arc, 2 * M_PI - 0.3 * M_PI, 1e-5);
    double s2, e2;
    on_arc(st.duty, st.arc, s2, e2);
    CHECK(ang_diff(s2, s1) < 1e-3);
    CHECK(ang_diff(e2, e1 - 0.4 * M_PI) < 1e-3);
    // back to own duty: one more retreat by π |d − d'|
    release_duty(p, st, cfg);
    NEAR(st.duty, 0.5, 1e-7);
    NEAR(st.arc, 2 * M_PI - 0.4 * M_PI, 1e-5);
    // centred: the arc never moves
    cfg.arc_edges = ARC_CENTRED;
    real arc = st.arc;
    set_duty(p, st, (real)0.2, cfg);
    CHECK(st.arc == arc);
    NEAR(arc_offset_step((real)0.1, (real)0.3, (real)0.5, ARC_RETREAT), 0.1 - 0.2 * M_PI + 2 * M_PI, 1e-5);
    // start-anchored: when regulation starts the ON arc is moved to start at phase 0
    Config ca = led_config();
    ca.arc_anchor = ANCHOR_START;
    Params p3;
    make_params(p3, (real)0.02, 800, (real)6.5e-7, 32, 24, 2, (real)0.3, 1, 0, ca.dt);
    State s3;
    init_state(s3, 24, 0, 1);
    set_duty(p3, s3, 0, ca);
    NEAR(s3.arc, 2 * M_PI - 0.2 * M_PI, 1e-5);
    double st3, en3;
    on_arc(s3.duty, s3.arc, st3, en3);
    CHECK(ang_diff(st3, 0) < 1e-3 && ang_diff(en3, 0.6 * M_PI) < 1e-3);
    set_duty(p3, s3, (real)0.1, ca);          // then retreat as usual: the start moves back by 2π Δd
    on_arc(s3.duty, s3.arc, st3, en3);
    CHECK(ang_diff(st3, -0.2 * M_PI) < 1e-3 && ang_diff(en3, 0.6 * M_PI) < 1e-3);
    NEAR(arc_offset_step((real)0.1, (real)0.3, (real)0.5, ARC_CENTRED), 0.1, 1e-7);
    // regulated at its own duty with no arc offset: the unregulated law bit for bit
    Config c2 = led_config();
    State a, b;
    init_state(a, 24, (real)0.3, 1);
    init_state(b, 24, (real)0.3, 1);
    set_duty(p, b, 0, c2);
    for (int q = 0; q < 200; q++) {
        uint16_t x = da_tick_one(p, a, (real)q * c2.h(), 0, c2, 0);
        uint16_t y = da_tick_one(p, b, (real)q * c2.h(), 0, c2, 0);
        CHECK(x == y);
    }
    CHECK(a.T == b.T && a.theta == b.theta && a.held == b.held);
}

static void test_consensus() {
    real f[4] = {1, 2, 3, 6};
    complete_graph_step(f, 4, (real)0.5, (real)0.05);
    real sum = f[0] + f[1] + f[2] + f[3];
    NEAR(sum, 12, 1e-5);
    NEAR(f[0], 3 + (1 - 3) * exp(-0.5 * 4 * 0.05), 1e-5);
    for (int q = 0; q < 400; q++) complete_graph_step(f, 4, (real)0.5, (real)0.05);
    for (int i = 0; i < 4; i++) NEAR(f[i], 3, 1e-5);
}

static void test_proto() {
    using namespace tclp;
    const uint8_t v[] = {'1', '2', '3', '4', '5', '6', '7', '8', '9'};
    CHECK(crc16(v, 9) == 0x29B1);  // CRC-16/CCITT-FALSE check value
    // COBS round trip, zeros everywhere
    uint8_t in[40], enc[48], dec[48];
    for (int trial = 0; trial < 200; trial++) {
        uint8_t n = (uint8_t)(trial % 40);
        for (uint8_t i = 0; i < n; i++) in[i] = (uint8_t)((trial * 7 + i * 13) % 5 == 0 ? 0 : (trial + i * 31) & 0xFF);
        uint8_t e = cobs_encode(in, n, enc);
        for (uint8_t i = 0; i < e; i++) CHECK(enc[i] != 0);
        memcpy(dec, enc, e);
        int16_t d = cobs_decode(dec, e);
        CHECK(d == n);
        CHECK(memcmp(dec, in, n) == 0);
    }
    const uint8_t bad1[] = {5, 1, 2};  // code runs past the end
    memcpy(dec, bad1, 3);
    CHECK(cobs_decode(dec, 3) == -1);
    // frames through the reader
    FrameReader r;
    uint8_t wire[MAX_ENCODED + 1];
    uint8_t pl[4] = {0, 1, 0, 2};
    uint8_t w = build_frame(MSG_TICK, 7, pl, 4, wire);
    uint8_t got = 0;
    for (uint8_t i = 0; i < w; i++) got = r.push(wire[i]);
    CHECK(got == HEADER + 4);
    CHECK(r.buf[1] == MSG_TICK && r.buf[2] == 7 && memcmp(r.buf + 3, pl, 4) == 0);
    CHECK(r.c.ok == 1 && r.c.frames == 1);
    // corrupt one byte: CRC (or COBS) failure, never a frame
    wire[2] ^= 0x40;
    got = 0;
    for (uint8_t i = 0; i < w; i++) got |= r.push(wire[i]);
    CHECK(got == 0);
    CHECK(r.c.bad_crc + r.c.bad_cobs == 1);
    // a run of garbage longer than the buffer, then a good frame: one overflow, then recovery
    for (int i = 0; i < 500; i++) r.push((uint8_t)(1 + i % 250));
    r.push(0);
    CHECK(r.c.bad_len == 1);
    w = build_frame(MSG_PING, 9, 0, 0, wire);
    got = 0;
    for (uint8_t i = 0; i < w; i++) got = r.push(wire[i]);
    CHECK(got == HEADER && r.buf[1] == MSG_PING && r.buf[2] == 9);
    // empty delimiters are idle, not frames
    uint32_t frames = r.c.frames;
    r.push(0);
    r.push(0);
    CHECK(r.c.frames == frames);
    // short frame (valid COBS, too short for header+CRC)
    r.push(3);
    r.push(1);
    r.push(1);
    r.push(0);
    CHECK(r.c.bad_len == 2);
    // wrong version
    uint8_t body[8] = {1, MSG_PING, 1, 0, 0};   // a version-1 host
    uint16_t crc = crc16(body, 3);
    body[3] = (uint8_t)crc;
    body[4] = (uint8_t)(crc >> 8);
    w = cobs_encode(body, 5, wire);
    wire[w++] = 0;
    for (uint8_t i = 0; i < w; i++) r.push(wire[i]);
    CHECK(r.c.bad_version == 1);
    CHECK(r.wrong_version == 1 && r.buf[1] == MSG_PING && r.buf[2] == 1);   // the app NACKs it (code 5)
    CHECK(PROTO_VERSION == 2 && NACK_BAD_VERSION == 5);
    // building (and COBS-encoding) in place gives the same wire bytes, zeros and all lengths
    for (uint8_t plen = 0; plen <= MAX_PAYLOAD; plen++) {
        uint8_t fb[FRAME_BUF], data[MAX_PAYLOAD];
        for (uint8_t i = 0; i < plen; i++) data[i] = (uint8_t)((i * 37 + plen) % 3 == 0 ? 0 : i * 11 + 1);
        memcpy(fb + FRAME_PAYLOAD, data, plen);
        uint8_t w2 = build_frame_in_place(MSG_TICK, 7, fb, plen);
        w = build_frame(MSG_TICK, 7, data, plen, wire);
        CHECK(w2 == w && memcmp(wire, fb, w) == 0);
    }
    // fields
    uint8_t b[4];
    put_f32(b, (float)-1.5);
    CHECK(get_f32(b) == (float)-1.5);
    put_u32(b, 0xA1B2C3D4UL);
    CHECK(b[0] == 0xD4 && get_u32(b) == 0xA1B2C3D4UL);
    put_u16(b, 0xBEEF);
    CHECK(get_u16(b) == 0xBEEF);
}

int main() {
    test_angles();
    test_switching();
    test_thermal();
    test_tick();
    test_lockout_under_chattering_duty();
    test_held_counter();
    test_set_duty_clipping();
    test_retreat_arc();
    test_consensus();
    test_proto();
    printf("%d checks, %d failures (real = %s)\n", checks, failures, sizeof(real) == 4 ? "float" : "double");
    return failures ? 1 : 0;
}
