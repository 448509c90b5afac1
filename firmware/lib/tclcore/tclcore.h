// tclcore — the TCL law of tclfleet (thermal model eq. 1, consensus eq. 10, switching law
// eq. 11 with the phase lock and the comfort guard, and the regulation duty channel with the
// compressor lock-out), header-only, no Arduino includes, no STL, no heap. Builds with avr-g++
// (16-bit int, 32-bit double) and with host g++.
//
// It is a line-by-line port of edge_agent/law (tick.py::da_tick, set_duty and the functions they
// call, regulation.py::duty_limits / arc_offset_step); the golden vectors in tests/golden pin the
// two together (tolerance in firmware/README.md).
//
// Duty channel (tick.py::set_duty): State::duty is the commanded duty d' in force, or DUTY_OWN
// (< 0) for "own d" (Python: duty is None); State::arc the ON-arc centre offset (rad, [0, 2π)).
// Lock-out: State::held counts the samples the switch has held its state — a uint32_t that
// saturates at HELD_LONG (2^32 − 1; Python starts it at 1 << 40 in an int64); both only ever
// compare it with a minimum of at most 65535 samples, so the saturation changes no decision.
// State::lockouts (ticks in which the lock-out held back a switch) saturates at 65535.
//
// Real type: TCL_REAL (default float — what the Uno computes; the host tests also build it
// with double).
#ifndef TCLCORE_H
#define TCLCORE_H

#include <math.h>
#include <stdint.h>

#ifndef TCL_REAL
#define TCL_REAL float
#endif

#ifndef TCL_MAX_AGENTS
#define TCL_MAX_AGENTS 6
#endif
#ifndef TCL_MAX_SAMPLES
#define TCL_MAX_SAMPLES 16
#endif

namespace tcl {

typedef TCL_REAL real;

// one set of math wrappers so that a float build never silently computes in double
inline float r_sin(float x) { return sinf(x); }
inline float r_exp(float x) { return expf(x); }
inline float r_floor(float x) { return floorf(x); }
inline float r_fabs(float x) { return fabsf(x); }
#if !defined(__AVR__)
inline double r_sin(double x) { return sin(x); }
inline double r_exp(double x) { return exp(x); }
inline double r_floor(double x) { return floor(x); }
inline double r_fabs(double x) { return fabs(x); }
#endif

static const real K_PI = (real)3.14159265358979323846;
static const real K_TWO_PI = (real)6.28318530717958647692;
static const real SECONDS_PER_HOUR = (real)3600.0;
static const real LOCKOUT_SLACK = (real)1.1;     // regulation.py: duty limits keep runs 10 % longer
static const real DUTY_OWN = (real)-1.0;         // State::duty when unregulated (Python: None)
static const uint32_t HELD_LONG = 0xFFFFFFFFul;  // "held since forever" (saturated samples count)

enum Guard { GUARD_FORCE_OFF = -1, GUARD_FREE = 0, GUARD_FORCE_ON = 1 };
enum PhaseMode { PHASE_LOCKED = 0, PHASE_ABSOLUTE = 1 };
enum ArcEdges { ARC_RETREAT = 0, ARC_CENTRED = 1 };
enum ArcAnchor { ANCHOR_CENTRE = 0, ANCHOR_START = 1 };

// Python's floor-mod `x % y` for y > 0: result in [0, y)
inline real fmod_floor(real x, real y) {
    real r = x - y * r_floor(x / y);
    if (r >= y) r -= y;   // rounding can land exactly on y
    if (r < 0) r += y;
    return r;
}

// switching.py
inline real wrap_angle(real x) { return fmod_floor(x + K_PI, K_TWO_PI) - K_PI; }
inline real duty_bias(real d) { return r_sin((K_PI - K_TWO_PI * d) / (real)2.0); }
inline uint8_t phase_switch(real theta, real s0) { return (r_sin(theta) - s0) >= 0 ? 1 : 0; }
inline real slot_phase(real f, real t, int16_t k, real alpha) { return K_TWO_PI * f * t + alpha * (real)k; }
inline real clip(real x, real lo, real hi) { return x < lo ? lo : (x > hi ? hi : x); }
inline real locked_phase_rate(real theta, real f, real t, int16_t k, real alpha, real gain, real max_dev) {
    real base = K_TWO_PI * f;
    real err = wrap_angle(slot_phase(f, t, k, alpha) - theta);
    return base + clip(gain * err, -max_dev * base, max_dev * base);
}

// thermal.py
inline real time_constant(real R, real C) { return SECONDS_PER_HOUR * R * C; }
inline real equilibrium_temperature(uint8_t s, real Ta, real P, real R) { return Ta - (real)s * P * R; }
inline real step_decay(real dt, real R, real C) { return r_exp(-dt / time_constant(R, C)); }

// comfort.py
inline uint8_t apply_guard(uint8_t s_law, int8_t guard) {
    return guard == GUARD_FORCE_ON ? 1 : (guard == GUARD_FORCE_OFF ? 0 : s_law);
}

// regulation.py::arc_offset_step: the ON-arc centre after the duty moves from d_old to d_new.
// Retreat: back by π |d_new − d_old|, wrapped to [0, 2π) by one conditional add; centred: kept.
inline real arc_offset_step(real offset, real d_old, real d_new, uint8_t edges) {
    if (edges == ARC_CENTRED) return offset;
    real c = offset - K_PI * r_fabs(d_new - d_old);
    return c < 0 ? c + K_TWO_PI : c;
}

// Static parameters of one TCL, with the derived quantities the tick needs (TCLParams).
struct Params {
    real Ta, Tmin, Tmax, Teq_on, s0, decay, f_nat, d;
    int16_t k;   // phase slot
};

// Dynamic state of one TCL (TCLState).
struct State {
    real T, theta, f;
    real duty;          // d' in force, or DUTY_OWN (< 0): own d
    real s0;            // duty_bias(duty) while regulated (Python recomputes it every tick: same value)
    real arc;           // ON-arc centre offset, rad, in [0, 2π)
    uint32_t held;      // samples the switch has held its state (saturating at HELD_LONG)
    uint8_t s;
    int8_t guard;
    uint16_t overrides;
    uint16_t lockouts;  // ticks in which the lock-out held back a switch (saturating)
};

// How the law is run (LawConfig); defaults as LawConfig's (lock-out off, eq. (11) frequency).
struct Config {
    real dt;
    uint8_t m;            // samples per tick
    uint8_t phase_mode;   // PhaseMode
    real lock_gain, max_rate_dev;
    uint8_t guard;        // guard on/off
    real guard_margin;
    uint16_t min_on, min_off;   // compressor lock-out, samples (LawConfig.lockout_samples(); 0: off)
    uint8_t arc_edges;          // ArcEdges
    uint8_t arc_anchor;         // ArcAnchor: where the arc sits when regulation starts
    real cycle_factor;          // the switch cycles at cycle_factor × the consensus frequency
    Config()
        : dt(1), m(10), phase_mode(PHASE_LOCKED), lock_gain((real)0.01), max_rate_dev((real)0.2), guard(1),
          guard_margin((real)0.5), min_on(0), min_off(0), arc_edges(ARC_RETREAT), arc_anchor(ANCHOR_CENTRE),
          cycle_factor(1) {}
    real h() const { return dt * (real)m; }
    bool lockout() const { return min_on != 0 || min_off != 0; }
};

// Derive Params from the physical parameters, exactly as TCLParams.__post_init__ + step_decay.
inline void make_params(Params& p, real P, real R, real C, real Ta, real Ts, real delta, real d, real f_nat,
                        int16_t k, real dt) {
    real half = (real)0.5 * delta;
    p.Ta = Ta;
    p.Tmin = Ts - half;
    p.Tmax = Ts + half;
    p.Teq_on = equilibrium_temperature(1, Ta, P, R);
    p.s0 = duty_bias(d);
    p.decay = step_decay(dt, R, C);
    p.f_nat = f_nat;
    p.d = d;
    p.k = k;
}

inline void init_state(State& st, real T0, real theta0, real f0) {
    st.T = T0;
    st.theta = theta0;
    st.f = f0;
    st.duty = DUTY_OWN;
    st.s0 = 0;
    st.arc = 0;
    st.held = HELD_LONG;
    st.s = 0;
    st.guard = GUARD_FREE;
    st.overrides = 0;
    st.lockouts = 0;
}

// tick.py::set_duty for one TCL, at a tick boundary before the tick (st.f = the consensus
// frequency in force): d' = clip(d + dd, max(d_min, 1e-3), min(d_max, 1 − 1e-3)) with
// d_min = 1.1 f_r min_on, d_max = 1 − 1.1 f_r min_off, f_r = f · cycle_factor · (1 + ρ),
// min_on/min_off in seconds (samples · dt); the arc moves per cfg.arc_edges. When regulation starts
// (duty was own d) with arc_anchor "start", the arc is first put to start at phase 0
// (tick.py::start_anchored_arcs: offset π d − π/2, wrapped to [0, 2π)).
inline void set_duty(const Params& p, State& st, real dd, const Config& cfg) {
    real fr = st.f * cfg.cycle_factor * ((real)1.0 + cfg.max_rate_dev);
    real lo = LOCKOUT_SLACK * fr * ((real)cfg.min_on * cfg.dt);
    real hi = (real)1.0 - LOCKOUT_SLACK * fr * ((real)cfg.min_off * cfg.dt);
    lo = lo > (real)1e-3 ? lo : (real)1e-3;                              // np.maximum
    real top = (real)1.0 - (real)1e-3;
    hi = hi < top ? hi : top;                                            // np.minimum
    real x = p.d + dd;
    x = x < lo ? lo : x;                                                 // np.clip: min(max(x, lo), hi)
    x = x > hi ? hi : x;
    if (x == st.duty) return;     // unchanged: the arc would move by π·0 (exactly nothing) — skip the work
    if (st.duty < 0 && cfg.arc_anchor == ANCHOR_START) {
        real c = K_PI * p.d - (real)0.5 * K_PI;
        st.arc = c < 0 ? c + K_TWO_PI : c;
    }
    st.arc = arc_offset_step(st.arc, st.duty < 0 ? p.d : st.duty, x, cfg.arc_edges);
    st.duty = x;
    st.s0 = duty_bias(x);
}

// tick.py::set_duty(dd=None): back to the TCL's own d (nothing to do if never regulated).
inline void release_duty(const Params& p, State& st, const Config& cfg) {
    if (st.duty < 0 || st.duty == p.d) return;
    st.arc = arc_offset_step(st.arc, st.duty, p.d, cfg.arc_edges);
    st.duty = p.d;
    st.s0 = p.s0;
}

// guard_update for one TCL; returns 1 when an override starts at this tick.
inline uint8_t guard_update(State& st, const Params& p, real margin) {
    if (st.guard == GUARD_FORCE_ON && st.T <= p.Tmax) st.guard = GUARD_FREE;
    if (st.guard == GUARD_FORCE_OFF && st.T >= p.Tmin) st.guard = GUARD_FREE;
    uint8_t hot = st.T > p.Tmax + margin;
    uint8_t cold = st.T < p.Tmin - margin;
    if (st.guard == GUARD_FREE && (hot || cold)) {
        st.guard = hot ? GUARD_FORCE_ON : GUARD_FORCE_OFF;
        return 1;
    }
    return 0;
}

// held + n samples, saturating at HELD_LONG
inline uint32_t held_add(uint32_t held, uint8_t n) { return held > HELD_LONG - n ? HELD_LONG : held + n; }

// tick.py::_tick_start for one TCL; returns the phase increment per sample, ω dt (rad).
inline real tick_start(const Params& p, State& st, real t, real alpha, const Config& cfg) {
    if (cfg.guard) {
        if (guard_update(st, p, cfg.guard_margin) && st.overrides != 0xFFFF) st.overrides++;
    } else {
        st.guard = GUARD_FREE;
    }
    // the switch may cycle faster than the consensus frequency (regulation); 1 is eq. (11)
    real f = cfg.cycle_factor == (real)1.0 ? st.f : st.f * cfg.cycle_factor;
    real omega;
    if (cfg.phase_mode == PHASE_ABSOLUTE) {
        st.theta = fmod_floor(slot_phase(f, t, p.k, alpha), K_TWO_PI);
        omega = K_TWO_PI * f;
    } else {
        omega = locked_phase_rate(st.theta, f, t, p.k, alpha, cfg.lock_gain, cfg.max_rate_dev);
    }
    return omega * cfg.dt;
}

// tick.py::da_tick for one TCL: st.f must already hold this tick's consensus frequency and the
// duty channel its command (set_duty / release_duty). Per sample: the law Θ[sin(θ − arc) − s0'],
// s0' = duty_bias(d'), then the guard, then the lock-out (a switch younger than min_on / min_off
// samples holds its state; a tick in which that happened counts once in st.lockouts).
// Writes the m switch samples to s_out (may be null) and returns them as a bit mask
// (bit j = sample j; m <= 16).
inline uint16_t da_tick_one(const Params& p, State& st, real t, real alpha, const Config& cfg, uint8_t* s_out) {
    real inc = tick_start(p, st, t, alpha, cfg);
    real s0 = p.s0, th = st.theta;          // tick.py::_duty_and_phase
    if (st.duty >= 0) {
        s0 = st.s0;                         // = duty_bias(st.duty), cached by set_duty
        th = st.theta - st.arc;
        if (th < 0) th += K_TWO_PI;
    }
    const bool lock = cfg.lockout();
    uint16_t bits = 0;
    real T = st.T;
    uint8_t cur = st.s, blocked = 0;
    // held before sample j is st.held + j until the first switch of the tick, then j − (sample of
    // the last switch): Python's per-sample counter, evaluated only where a switch is asked for
    int8_t js = -1;
    uint16_t need = cur ? cfg.min_on : cfg.min_off;
    for (uint8_t j = 0; j < cfg.m; j++) {
        uint8_t s = apply_guard(phase_switch(th + (real)j * inc, s0), st.guard);
        if (s != cur) {
            if (lock) {
                uint32_t held = js < 0 ? held_add(st.held, j) : (uint32_t)(j - js);
                if (held < need) {
                    s = cur;
                    blocked = 1;
                }
            }
            if (s != cur) {
                js = (int8_t)j;
                need = s ? cfg.min_on : cfg.min_off;
            }
        }
        cur = s;
        if (s_out) s_out[j] = s;
        if (s) bits |= (uint16_t)(1u << j);
        real Teq = s ? p.Teq_on : p.Ta;
        T = Teq + (T - Teq) * p.decay;
    }
    st.T = T;
    st.s = cur;
    st.held = js < 0 ? held_add(st.held, cfg.m) : (uint32_t)(cfg.m - js);
    if (blocked && st.lockouts != 0xFFFF) st.lockouts++;
    st.theta = fmod_floor(st.theta + (real)cfg.m * inc, K_TWO_PI);
    return bits;
}

// tick.py::hysteresis_tick for one TCL: the plain thermostat of eq. (1), sample by sample
// (the agent's "thermostat" mode), under the same lock-out as the law (a thermostat taking over
// when a command expires may find the switch younger than its lock-out). Returns the samples as
// a bit mask like da_tick_one.
inline uint16_t hysteresis_tick_one(const Params& p, State& st, const Config& cfg, uint8_t* s_out) {
    uint16_t bits = 0;
    real T = st.T;
    uint8_t cur = st.s;
    uint32_t held = st.held;
    const bool lock = cfg.lockout();
    bool blocked = false;
    for (uint8_t j = 0; j < cfg.m; j++) {
        uint8_t s = T > p.Tmax ? 1 : (T < p.Tmin ? 0 : cur);
        if (lock && s != cur && held < (uint32_t)(cur ? cfg.min_on : cfg.min_off)) {
            s = cur;
            blocked = true;
        }
        held = s != cur ? 1u : held_add(held, 1);
        cur = s;
        if (s_out) s_out[j] = s;
        if (s) bits |= (uint16_t)(1u << j);
        real Teq = s ? p.Teq_on : p.Ta;
        T = Teq + (T - Teq) * p.decay;
    }
    st.T = T;
    st.s = cur;
    st.held = held;
    if (blocked && st.lockouts != 0xFFFF) st.lockouts++;
    return bits;
}

// da_tick over n TCLs; samples[j] gets bit i set when TCL i is ON at sample j.
inline void da_tick(const Params* p, State* st, uint8_t n, real t, real alpha, const Config& cfg,
                    uint8_t* samples) {
    for (uint8_t j = 0; j < cfg.m; j++) samples[j] = 0;
    for (uint8_t i = 0; i < n; i++) {
        uint16_t bits = da_tick_one(p[i], st[i], t, alpha, cfg, 0);
        for (uint8_t j = 0; j < cfg.m; j++)
            if (bits & (1u << j)) samples[j] |= (uint8_t)(1u << i);
    }
}

// consensus.py::complete_graph_step: exact eq. (10) on the complete graph over h seconds.
inline void complete_graph_step(real* f, uint8_t n, real W, real h) {
    if (n == 0) return;
    real sum = 0;
    for (uint8_t i = 0; i < n; i++) sum += f[i];
    real mean = sum / (real)n;
    real g = r_exp(-W * (real)n * h);
    for (uint8_t i = 0; i < n; i++) f[i] = mean + (f[i] - mean) * g;
}

}  // namespace tcl

#endif  // TCLCORE_H
