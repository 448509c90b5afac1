// Host driver for the golden vectors: reads the inputs of a run (text, written by
// tclfleet.firmware.golden.write_inputs from tests/golden/*.json) on stdin, runs tcl::da_tick
// tick by tick, prints the switch samples and the final state. Built with TCL_REAL=float (what
// the Uno computes) and TCL_REAL=double.
//
// input:  dt m phase_mode lock_gain max_rate_dev guard guard_margin
//         n ticks
//         n lines: P R C Ta Ts delta d f_nat k T0 theta0
//         ticks lines: t alpha f_0 .. f_{n-1}
// output: one line per tick: m hex bytes (bit i = TCL i ON at that sample)
//         T <n values> / theta <n values> / overrides <n values>
#include <stdio.h>
#include <stdlib.h>

#include "tclcore.h"

int main() {
    double dt, lock_gain, max_dev, margin;
    int m, mode, guard, n, ticks;
    if (scanf("%lf %d %d %lf %lf %d %lf", &dt, &m, &mode, &lock_gain, &max_dev, &guard, &margin) != 7) return 3;
    if (scanf("%d %d", &n, &ticks) != 2 || n < 1 || n > TCL_MAX_AGENTS || m < 1 || m > TCL_MAX_SAMPLES) return 3;
    tcl::Config cfg;
    cfg.dt = (tcl::real)dt;
    cfg.m = (uint8_t)m;
    cfg.phase_mode = (uint8_t)mode;
    cfg.lock_gain = (tcl::real)lock_gain;
    cfg.max_rate_dev = (tcl::real)max_dev;
    cfg.guard = (uint8_t)guard;
    cfg.guard_margin = (tcl::real)margin;
    tcl::Params p[TCL_MAX_AGENTS];
    tcl::State st[TCL_MAX_AGENTS];
    for (int i = 0; i < n; i++) {
        double P, R, C, Ta, Ts, delta, d, f_nat, T0, theta0;
        int k;
        if (scanf("%lf %lf %lf %lf %lf %lf %lf %lf %d %lf %lf", &P, &R, &C, &Ta, &Ts, &delta, &d, &f_nat, &k, &T0,
                  &theta0) != 11)
            return 3;
        tcl::make_params(p[i], (tcl::real)P, (tcl::real)R, (tcl::real)C, (tcl::real)Ta, (tcl::real)Ts,
                         (tcl::real)delta, (tcl::real)d, (tcl::real)f_nat, (int16_t)k, cfg.dt);
        tcl::init_state(st[i], (tcl::real)T0, (tcl::real)theta0, (tcl::real)f_nat);
    }
    uint8_t samples[TCL_MAX_SAMPLES];
    for (int q = 0; q < ticks; q++) {
        double t, alpha;
        if (scanf("%lf %lf", &t, &alpha) != 2) return 3;
        for (int i = 0; i < n; i++) {
            double f;
            if (scanf("%lf", &f) != 1) return 3;
            st[i].f = (tcl::real)f;
        }
        tcl::da_tick(p, st, (uint8_t)n, (tcl::real)t, (tcl::real)alpha, cfg, samples);
        for (int j = 0; j < m; j++) printf("%02x", samples[j]);
        printf("\n");
    }
    printf("T");
    for (int i = 0; i < n; i++) printf(" %.9g", (double)st[i].T);
    printf("\ntheta");
    for (int i = 0; i < n; i++) printf(" %.9g", (double)st[i].theta);
    printf("\noverrides");
    for (int i = 0; i < n; i++) printf(" %u", (unsigned)st[i].overrides);
    printf("\n");
    return 0;
}
