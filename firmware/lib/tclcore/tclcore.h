// tclcore — the TCL law of tclfleet (thermal model eq. 1, consensus eq. 10, switching law
// eq. 11 with the phase lock and the comfort guard), header-only, no Arduino includes, no STL,
// no heap. Builds with avr-g++ (16-bit int, 32-bit double) and with host g++.
//
// It is a line-by-line port of edge_agent/law (tick.py::da_tick and the functions it calls);
// the golden vectors in tests/golden pin the two together (tolerance in firmware/README.md).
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
#if !defined(__AVR__)
inline double r_sin(double x) { return sin(x); }
inline double r_exp(double x) { return exp(x); }
inline double r_floor(double x) { return floor(x); }
#endif

static const real K_PI = (real)3.14159265358979323846;
static const real K_TWO_PI = (real)6.28318530717958647692;
static const real SECONDS_PER_HOUR = (real)3600.0;

enum Guard { GUARD_FORCE_OFF = -1, GUARD_FREE = 0, GUARD_FORCE_ON = 1 };
enum PhaseMode { PHASE_LOCKED = 0, PHASE_ABSOLUTE = 1 };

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

// Static parameters of one TCL, with the derived quantities the tick needs (TCLParams).
struct Params {
    real Ta, Tmin, Tmax, Teq_on, s0, decay, f_nat;
    int16_t k;   // phase slot
};

// Dynamic state of one TCL (TCLState).
struct State {
    real T, theta, f;
    uint8_t s;
    int8_t guard;
    uint16_t overrides;
};

// How the law is run (LawConfig).
struct Config {
    real dt;
    uint8_t m;            // samples per tick
    uint8_t phase_mode;   // PhaseMode
    real lock_gain, max_rate_dev;
    uint8_t guard;        // guard on/off
    real guard_margin;
    real h() const { return dt * (real)m; }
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
    p.k = k;
}

inline void init_state(State& st, real T0, real theta0, real f0) {
    st.T = T0;
    st.theta = theta0;
    st.f = f0;
    st.s = 0;
    st.guard = GUARD_FREE;
    st.overrides = 0;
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

// tick.py::_tick_start for one TCL; returns the phase increment per sample, ω dt (rad).
inline real tick_start(const Params& p, State& st, real t, real alpha, const Config& cfg) {
    if (cfg.guard) {
        if (guard_update(st, p, cfg.guard_margin) && st.overrides != 0xFFFF) st.overrides++;
    } else {
        st.guard = GUARD_FREE;
    }
    real omega;
    if (cfg.phase_mode == PHASE_ABSOLUTE) {
        st.theta = fmod_floor(slot_phase(st.f, t, p.k, alpha), K_TWO_PI);
        omega = K_TWO_PI * st.f;
    } else {
        omega = locked_phase_rate(st.theta, st.f, t, p.k, alpha, cfg.lock_gain, cfg.max_rate_dev);
    }
    return omega * cfg.dt;
}

// tick.py::da_tick for one TCL: st.f must already hold this tick's consensus frequency.
// Writes the m switch samples to s_out (may be null) and returns them as a bit mask
// (bit j = sample j; m <= 16).
inline uint16_t da_tick_one(const Params& p, State& st, real t, real alpha, const Config& cfg, uint8_t* s_out) {
    real inc = tick_start(p, st, t, alpha, cfg);
    uint16_t bits = 0;
    real T = st.T;
    uint8_t s = st.s;
    for (uint8_t j = 0; j < cfg.m; j++) {
        s = apply_guard(phase_switch(st.theta + (real)j * inc, p.s0), st.guard);
        if (s_out) s_out[j] = s;
        if (s) bits |= (uint16_t)(1u << j);
        real Teq = s ? p.Teq_on : p.Ta;
        T = Teq + (T - Teq) * p.decay;
    }
    st.T = T;
    st.s = s;
    st.theta = fmod_floor(st.theta + (real)cfg.m * inc, K_TWO_PI);
    return bits;
}

// tick.py::hysteresis_tick for one TCL: the plain thermostat of eq. (1), sample by sample
// (the agent's "thermostat" mode). Returns the samples as a bit mask like da_tick_one.
inline uint16_t hysteresis_tick_one(const Params& p, State& st, const Config& cfg, uint8_t* s_out) {
    uint16_t bits = 0;
    real T = st.T;
    uint8_t s = st.s;
    for (uint8_t j = 0; j < cfg.m; j++) {
        s = T > p.Tmax ? 1 : (T < p.Tmin ? 0 : s);
        if (s_out) s_out[j] = s;
        if (s) bits |= (uint16_t)(1u << j);
        real Teq = s ? p.Teq_on : p.Ta;
        T = Teq + (T - Teq) * p.decay;
    }
    st.T = T;
    st.s = s;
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
