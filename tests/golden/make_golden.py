"""Generate the golden vectors that pin the law across its three hosts.

    python tests/golden/make_golden.py      # rewrites tests/golden/*.json

Each file gives the inputs of a short run — TCL parameters, initial state, and for every control
tick the fleet clock, α and the consensus frequency each TCL is handed — and the switch state
the reference tick (:func:`edge_agent.law.da_tick`) produces at every sample, plus the final
temperatures and phases. The Python agent must reproduce ``s`` bit for bit; the C++ core
(float32 on AVR) within the tolerance stated in ``firmware/README.md``.

``da_regulation4.json`` adds the regulation duty channel: every tick also hands each TCL a duty
offset ``dd`` (``null``: own duty), applied with :func:`edge_agent.law.set_duty` before the tick,
with the compressor lock-out on; it records the lock-out counts and the final duty-channel state
too. The other files do not use the duty channel (their bytes never change).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from edge_agent.law import LawConfig, TCLParams, TCLState, complete_graph_step, da_tick, rc_from_cycle, set_duty

HERE = Path(__file__).parent

# The regulation signal of da_regulation4: (duration s, r) — r None: unregulated (own duty),
# "chatter": r = ±1 alternating every control tick (a duty command the lock-out must survive).
REG_SIGNAL = [(3.0, None), (1.0, 0.0), (1.0, 0.5), (1.5, 1.0), (1.0, 0.25), (1.0, -0.5), (1.5, -1.0), (1.0, 0.0),
              (1.0, "chatter"), (1.0, 1.0), (1.0, -0.25), (1.0, 0.0)]
REG_AMPLITUDE = 0.15     # duty; d ± 0.15 reaches the lock-out duty limits (≈ 0.34 / 0.66 at 1 Hz): clipped


def reg_signal(i: int, h: float) -> float | None:
    """r at control tick ``i`` (tick length ``h``) of :data:`REG_SIGNAL`; 0 after its end."""
    t, acc = i * h, 0.0
    for dur, r in REG_SIGNAL:
        if t < acc + dur - 1e-9:
            return (1.0 if i % 2 == 0 else -1.0) if r == "chatter" else r
        acc += dur
    return 0.0


def make(name: str, n: int, f_rng, d_rng, Ts: float, delta: float, Ta: float, P: float, cfg: LawConfig,
         n_ticks: int, W: float, schedule: list[tuple[float, float, bool]], seed: int, duty=None) -> dict:
    """``schedule``: (from t, alpha, consensus on) — consensus off means each TCL at f_nat.

    ``duty``: optional ``f(i) -> dd`` (one float for every TCL, or None: own duty) at tick ``i``,
    handed to :func:`set_duty` before the tick (the regulation vectors)."""
    rng = np.random.default_rng(seed)
    f = np.round(rng.uniform(*f_rng, n), 6)
    d = np.round(rng.uniform(*d_rng, n), 4)
    R, C = rc_from_cycle(f, d, P, Ta, Ts, delta)
    p = TCLParams(P=np.full(n, P), R=R, C=C, Ta=np.full(n, Ta), Ts=np.full(n, Ts), delta=np.full(n, delta),
                  d=d, f_nat=f)
    T0 = np.round(rng.uniform(p.Tmin - 0.8, p.Tmax + 0.8), 3)   # some start outside: exercises the guard
    theta0 = np.round(rng.uniform(0, 2 * np.pi, n), 6)
    k = np.arange(n)
    st = TCLState(T=T0, s=np.zeros(n), theta=theta0, f=f.copy())
    ticks, s_all = [], []
    fc = f.copy()
    for i in range(n_ticks):
        t = i * cfg.h
        alpha, cons = next((a, c) for (t0, a, c) in reversed(schedule) if t >= t0 - 1e-12)
        fc = complete_graph_step(fc, W, cfg.h) if cons else f.copy()
        st.f = fc.copy()
        tick = {"t": t, "alpha": alpha, "f": st.f.tolist()}
        if duty is not None:
            dd = duty(i)
            set_duty(p, st, None if dd is None else np.full(n, dd), cfg)
            tick["dd"] = [dd] * n
        s = da_tick(p, st, t, k, alpha, cfg)
        ticks.append(tick)
        s_all.append(s.T.tolist())  # per TCL: m samples
    config = {"dt": cfg.dt, "samples_per_tick": cfg.samples_per_tick, "phase_mode": cfg.phase_mode,
              "lock_gain": cfg.lock_gain, "max_rate_dev": cfg.max_rate_dev, "guard": cfg.guard,
              "guard_margin": cfg.guard_margin}
    expected = {"s": s_all, "T_end": st.T.tolist(), "theta_end": st.theta.tolist(),
                "overrides": st.overrides.tolist()}
    if duty is not None:
        config.update(min_on=cfg.min_on, min_off=cfg.min_off, arc_edges=cfg.arc_edges, cycle_factor=cfg.cycle_factor)
        expected.update(lockouts=st.lockouts.tolist(), held_end=st.held.tolist(),
                        duty_end=None if st.duty is None else st.duty.tolist(), arc_end=st.arc.tolist())
    return {
        "name": name,
        "law": "da",
        "config": config,
        "tcls": [{"P": float(p.P[i]), "R": float(p.R[i]), "C": float(p.C[i]), "Ta": Ta, "Ts": Ts, "delta": delta,
                  "d": float(d[i]), "f_nat": float(f[i]), "k": int(k[i]), "T0": float(T0[i]),
                  "theta0": float(theta0[i])} for i in range(n)],
        "ticks": ticks,
        "expected": expected,
    }


def main() -> None:
    # The paper's hardware run: 4 LEDs, random until 6.25 s, synchronised (α = 0) until 12 s,
    # then desynchronised with α = π/2. LED "TCLs" cycle at ~1 Hz; 10 ms samples, 50 ms ticks.
    hw = make("hardware4", 4, (0.9, 1.1), (0.45, 0.55), Ts=24.0, delta=2.0, Ta=32.0, P=0.02,
              cfg=LawConfig(min_on=0.0, min_off=0.0, dt=0.01, samples_per_tick=5, lock_gain=4.0, max_rate_dev=0.5, guard=False),
              n_ticks=360, W=0.5, schedule=[(0.0, 0.0, False), (6.25, 0.0, True), (12.0, np.pi / 2, True)], seed=4)
    # Fix the lock off during the random phase: encode it as lock_gain applying throughout but consensus off
    # means f = f_nat; the lock still steers toward slot 0-phases — the firmware does exactly the same.
    (HERE / "da_hardware4.json").write_text(json.dumps(hw) + "\n")
    case = make("case1_small", 6, (0.0029, 0.0033), (0.422, 0.482), Ts=27.0, delta=3.0, Ta=32.0, P=1.66,
                cfg=LawConfig(min_on=0.0, min_off=0.0, dt=1.0, samples_per_tick=10, lock_gain=0.01, max_rate_dev=0.2, guard=True,
                              guard_margin=0.5),
                n_ticks=400, W=5e-4, schedule=[(0.0, 2 * np.pi / 6, True)], seed=1)
    (HERE / "da_case1_small.json").write_text(json.dumps(case) + "\n")
    # Regulation on the LED fleet: 4 TCLs in hardware4's ranges, consensus and α = π/2 from the
    # start (desynchronised once the lock has settled), compressor lock-out 0.2 s = 20 samples,
    # retreating arcs; own duty for 3 s, then a common duty offset dd = 0.15 · r(t) (REG_SIGNAL:
    # steps to ±1 — clipped at the lock-out duty limits — and a second of ±1 chatter).
    reg_cfg = LawConfig(dt=0.01, samples_per_tick=5, lock_gain=4.0, max_rate_dev=0.5, guard=False, min_on=0.2,
                        min_off=0.2, arc_edges="retreat", cycle_factor=1.0)

    def dd_at(i: int) -> float | None:
        r = reg_signal(i, reg_cfg.h)
        return None if r is None else round(REG_AMPLITUDE * r, 4)   # a multiple of 1e-4: exact on the wire
    n_reg = int(round(sum(dur for dur, _ in REG_SIGNAL) / reg_cfg.h))
    reg = make("regulation4", 4, (0.9, 1.1), (0.45, 0.55), Ts=24.0, delta=2.0, Ta=32.0, P=0.02, cfg=reg_cfg,
               n_ticks=n_reg, W=0.5, schedule=[(0.0, np.pi / 2, True)], seed=7, duty=dd_at)
    (HERE / "da_regulation4.json").write_text(json.dumps(reg) + "\n")


if __name__ == "__main__":
    main()
