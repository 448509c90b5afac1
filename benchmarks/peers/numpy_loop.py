"""The plain numpy reference loop of the peers benchmark: N hysteresis thermostats, eq. (1), 1 s steps.

    python numpy_loop.py fleet.npz power.csv

Reads the fleet ``bench_peers.py`` wrote (R °C/kW, C kWh/°C, P kW, Ta, Tmin, Tmax °C, initial T and
s), advances every TCL every second exactly (``T⁺ = T_eq + (T − T_eq) e^{−dt/τ}``, the switch read
at the start of the second as a thermostat does), and writes ``t_s,p_agg_kW`` — what a user would
write in an afternoon, run as its own process so that it is timed like the other tools. Prints the
loop's own seconds (without start-up and output) as JSON on stdout.
"""

import json
import sys
import time

import numpy as np


def main() -> None:
    src, out = sys.argv[1], sys.argv[2]
    z = np.load(src)
    R, C, P, Ta, Tmin, Tmax = (z[k] for k in ("R", "C", "P", "Ta", "Tmin", "Tmax"))
    T, s = z["T0"].copy(), z["s0"].astype(np.int8)
    steps, dt = int(z["steps"]), float(z["dt"])
    t0 = time.perf_counter()
    decay = np.exp(-dt / (3600.0 * R * C))
    Teq_on = Ta - P * R
    p = np.empty(steps)
    for k in range(steps):
        s = np.where(T > Tmax, 1, np.where(T < Tmin, 0, s)).astype(np.int8)
        Teq = np.where(s == 1, Teq_on, Ta)
        T = Teq + (T - Teq) * decay
        p[k] = P @ s
    loop = time.perf_counter() - t0
    np.savetxt(out, np.column_stack([np.arange(steps) * dt, p]), delimiter=",", header="t_s,p_agg_kW",
               comments="", fmt=["%.6g", "%.6f"])
    print(json.dumps({"loop_s": loop}))


if __name__ == "__main__":
    main()
