// Host driver for the golden vectors: reads the inputs of a run (text, written by
// tclfleet.firmware.golden.write_inputs from tests/golden/*.json) on stdin, runs tcl::da_tick
// tick by tick, prints the switch samples and the final state. Built with TCL_REAL=float (what
// the Uno computes) and TCL_REAL=double.
//
// input:  dt m phase_mode lock_gain max_rate_dev guard guard_margin min_on min_off arc_edges arc_anchor
//         cycle_factor      (min_on/min_off in samples; arc_edges 0 retreat, 1 centred; arc_anchor 0 centre, 1 start)
//         n ticks has_dd
//         n lines: P R C Ta Ts delta d f_nat k T0 theta0
//         ticks lines: t alpha f_0 .. f_{n-1} [dd_0 .. dd_{n-1} when has_dd; nan = own d (None)]
// output: one line per tick: m hex bytes (bit i = TCL i ON at that sample)
//         T / theta / overrides / lockouts / held / duty (nan = own d) / arc, <n values> each
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "tclcore.h"

int main() {
    double dt, lock_gain, max_dev, margin, cycle_factor;
    int m, mode, guard, n, ticks, min_on, min_off, arc_edges, arc_anchor, has_dd;
    if (scanf("%lf %d %d %lf %lf %d %lf %d %d %d %d %lf", &dt, &m, &mode, &lock_gain, &max_dev, &guard, &margin,
              &min_on, &min_off, &arc_edges, &arc_anchor, &cycle_factor) != 12)
        return 3;
    if (scanf("%d %d %d", &n, &ticks, &has_dd) != 3 || n < 1 || n > TCL_MAX_AGENTS || m < 1 || m > TCL_MAX_SAMPLES ||
        min_on < 0 || min_on > 0xFFFF || min_off < 0 || min_off > 0xFFFF)
        return 3;
    tcl::Config cfg;
    cfg.dt = (tcl::real)dt;
    cfg.m = (uint8_t)m;
    cfg.phase_mode = (uint8_t)mode;
    cfg.lock_gain = (tcl::real)lock_gain;
    cfg.max_rate_dev = (tcl::real)max_dev;
    cfg.guard = (uint8_t)guard;
    cfg.guard_margin = (tcl::real)margin;
    cfg.min_on = (uint16_t)min_on;
    cfg.min_off = (uint16_t)min_off;
    cfg.arc_edges = (uint8_t)arc_edges;
    cfg.arc_anchor = (uint8_t)arc_anchor;
    cfg.cycle_factor = (tcl::real)cycle_factor;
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
        for (int i = 0; i < n && has_dd; i++) {   // the duty command, at the tick boundary
            double dd;
            if (scanf("%lf", &dd) != 1) return 3;
            if (isnan(dd))
                tcl::release_duty(p[i], st[i], cfg);
            else
                tcl::set_duty(p[i], st[i], (tcl::real)dd, cfg);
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
    printf("\nlockouts");
    for (int i = 0; i < n; i++) printf(" %u", (unsigned)st[i].lockouts);
    printf("\nheld");
    for (int i = 0; i < n; i++) printf(" %lu", (unsigned long)st[i].held);
    printf("\nduty");
    for (int i = 0; i < n; i++) {
        if (st[i].duty < 0)
            printf(" nan");
        else
            printf(" %.9g", (double)st[i].duty);
    }
    printf("\narc");
    for (int i = 0; i < n; i++) printf(" %.9g", (double)st[i].arc);
    printf("\n");
    return 0;
}
