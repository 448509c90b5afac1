"""Population-simulator throughput: TCL-steps per second, event engine vs time stepping.

    .venv/bin/python benchmarks/bench_simulator.py [--sizes 1000 10000 100000] [--hours 24]

For each law (DA eq. (11), thermostat eq. (1)) and N, implementations of the *same* scenario run
in this process:

* ``events``  — the simulator's default engine (one closed-form step per control tick), with its
  compiled ticks (``tclfleet/sim/kernels.py``, numba) when numba is installed (loaded once, before
  the first row: ``tclfleet simulate`` loads them only for runs of ≥ 10⁷ TCL-ticks, where their
  ~0.9 s start-up pays off, see ``kernels.worth_it``);
* ``events_numpy`` — the same engine in numpy (``edge_agent.law.da_tick_events``), the form it
  had before the kernels and the one a base install without numba runs;
* ``stepped`` — a plain time-stepped numpy loop over every 1 s sample (the reference tick);
* ``naive``   — a per-agent pure-Python loop (math module), measured on a small N.

The control tick ``h`` (consensus, phase lock and comfort guard run once per tick) is a scenario
choice; runs are made at h = 10 s and h = 60 s. A TCL-step is one TCL advanced by one 1 s sample of P_agg. The stepped baseline runs a shorter
slice of TCL time (``--baseline-hours``) — rates, not totals, are compared. Peak memory is
tracemalloc's peak in a separate untimed run of ``--mem-hours`` (tracing slows numpy's many
temporaries, so timed runs are never traced). The compiled kernels are compiled (or loaded from numba's cache)
by a short warm-up run before the first timed row. Every row carries the commit, date and load
average at its start (``provenance.row_start``; ``"overloaded"`` when the 1-min load average exceeds
the core count). Results print and go to benchmarks/results/simulator.json.

``--threads-only`` runs the thread rows instead (``thread_rows``, merged into the same file): at
N = 10⁵ over 24 h one thread against two in this process, P_agg compared bit for bit, and N = 10⁶
for 24 h of DA at h = 10 s on every thread (``TCLFLEET_THREADS`` or every core).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
import tracemalloc
from pathlib import Path

import numpy as np
from provenance import row_start

from tclfleet.sim import kernels
from tclfleet.sim.population import simulate
from tclfleet.sim.scenario import parse_scenario

RESULTS = Path(__file__).parent / "results"


def scenario(law: str, n: int, hours: float, engine: str, control_step: float) -> dict:
    return {
        "name": f"bench_{law}_{n}", "seed": 1,
        "fleet": {"n": n, "law": law, "P": 1.66, "Ts": 24.0, "delta": 2.0, "Ta": 32.0,
                  "f": [0.0026, 0.0036], "d": [0.4812, 0.5354]},
        "control": {"W": 2e-3 / n, "alpha": "2pi/N", "lock_gain": min(0.01, 1.0 / control_step)},
        "time": {"duration": hours * 3600, "dt": 1.0, "control_step": control_step, "output_every": 600.0,
                 "steady_after": hours * 1800, "engine": engine},
        "output": {"sample_tcls": 0},
    }


def timed(raw: dict, compiled: bool = True) -> tuple[float, float, object]:
    """Wall time (s), NaN (memory: :func:`peak_mib`) and result of one run; ``compiled=False``: numpy events."""
    sc = parse_scenario(raw)
    was = kernels.AVAILABLE
    kernels.AVAILABLE = was and compiled
    try:
        return _timed(sc)
    finally:
        kernels.AVAILABLE = was


def _timed(sc) -> tuple[float, float, object]:
    t0 = time.perf_counter()
    res = simulate(sc, progress=False)
    return time.perf_counter() - t0, float("nan"), res


def peak_mib(raw: dict, compiled: bool = True) -> float:
    """tracemalloc's peak of one run, MiB — a separate, untimed run: tracing every allocation slows
    the numpy engines (many temporaries) far more than the compiled one, so it never overlaps timing."""
    was = kernels.AVAILABLE
    kernels.AVAILABLE = was and compiled
    tracemalloc.start()
    try:
        simulate(parse_scenario(raw), progress=False)
        return tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
        kernels.AVAILABLE = was


def naive_rate(n: int = 200, seconds: int = 3600) -> float:
    """Per-agent Python loop of the DA law (locked phase, exact thermal update), TCL-steps/s."""
    rng = np.random.default_rng(0)
    f = list(rng.uniform(0.0026, 0.0036, n))
    d = list(rng.uniform(0.4812, 0.5354, n))
    from edge_agent.law import rc_from_cycle

    R, C = rc_from_cycle(np.array(f), np.array(d), 1.66, 32.0, 24.0, 2.0)
    dec = [math.exp(-1.0 / (3600 * r * c)) for r, c in zip(R, C)]
    s0 = [math.cos(math.pi * x) for x in d]
    theta = list(rng.uniform(0, 2 * math.pi, n))
    T = [24.0] * n
    alpha = 2 * math.pi / n
    t0 = time.perf_counter()
    for step in range(seconds):
        t = float(step)
        mean = sum(f) / n
        for i in range(n):
            f[i] = mean + (f[i] - mean) * math.exp(-2e-3 / n * n)
            target = 2 * math.pi * f[i] * t + alpha * i
            err = (target - theta[i] + math.pi) % (2 * math.pi) - math.pi
            base = 2 * math.pi * f[i]
            theta[i] += base + max(-0.2 * base, min(0.2 * base, 0.01 * err))
            s = 1 if math.sin(theta[i]) >= s0[i] else 0
            teq = 32.0 - s * 1.66 * R[i]
            T[i] = teq + (T[i] - teq) * dec[i]
    return n * seconds / (time.perf_counter() - t0)


def thread_rows(n_ratio: int, hours_ratio: float, n_big: int, hours_big: float, laws: list[str]) -> list[dict]:
    """Both cores (issue 30): at N = ``n_ratio`` one thread against two, same process, P_agg compared
    bit for bit; then N = ``n_big`` for ``hours_big`` h (DA, h = 10 s) on every thread (target 120 s)."""
    rows = []
    for law in laws:
        prov = row_start()
        raw = scenario(law, n_ratio, hours_ratio, "events", 10.0)
        walls, res = {}, {}
        cpu = {}
        for thr in (1, 2):
            kernels.set_threads(thr)
            c0 = time.process_time()
            walls[thr], _, res[thr] = timed(raw)
            cpu[thr] = time.process_time() - c0
        kernels.set_threads(None)
        same = bool(np.array_equal(res[1].p_agg, res[2].p_agg)
                    and np.array_equal(res[1].f_stats, res[2].f_stats) and res[1].comfort == res[2].comfort)
        row = {"kind": "threads_ratio", "law": law, "n": n_ratio, "hours": hours_ratio, "control_step_s": 10.0,
               "wall_s_1_thread": walls[1], "wall_s_2_threads": walls[2], "speedup_2_threads": walls[1] / walls[2],
               "target_speedup_min": 1.7, "p_agg_bit_identical": same, "block": kernels.BLOCK,
               "cpu_s_1_thread": cpu[1], "cpu_s_2_threads": cpu[2], "cores_used_2_threads": cpu[2] / walls[2],
               "events_kernel": res[2].metrics["events_kernel"], **_build(), **prov, "loadavg_end": _load()}
        rows.append(row)
        print(f"{law:10s} N={n_ratio:>7,d} {hours_ratio:g} h h=10s  1 thread {walls[1]:.1f} s  2 threads "
              f"{walls[2]:.1f} s  speed-up {row['speedup_2_threads']:.2f}x ({row['cores_used_2_threads']:.2f} cores used)  "
              f"bit-identical {same}  "
              f"load {prov['loadavg'][0]}->{row['loadavg_end'][0]}", flush=True)
    if n_big:
        prov = row_start()
        c0 = time.process_time()
        w, _, res = timed(scenario("da", n_big, hours_big, "events", 10.0))
        cpu_big = time.process_time() - c0
        row = {"kind": "million", "law": "da", "n": n_big, "hours": hours_big, "control_step_s": 10.0,
               "threads": kernels.threads, "wall_s": w, "target_wall_s_max": 120.0, "cpu_s": cpu_big,
               "cores_used": cpu_big / w,
               "tcl_steps_per_s": n_big * res.p_agg.size / w, "events_kernel": res.metrics["events_kernel"],
               "block": kernels.BLOCK, **_build(), **prov, "loadavg_end": _load()}
        rows.append(row)
        print(f"da         N={n_big:>7,d} {hours_big:g} h h=10s  {kernels.threads} threads  {w:.1f} s  "
              f"(target <= 120 s; {cpu_big / w:.2f} cores used)  load {prov['loadavg'][0]}->{row['loadavg_end'][0]}", flush=True)
    return rows


def _build() -> dict:
    """The build measured: the base commit and whether the work tree had uncommitted changes."""
    c = row_start()["commit"]
    return {"base_commit": c.removesuffix("-dirty"), "working_tree": c.endswith("-dirty")}


def _load() -> list[float]:
    return [round(x, 2) for x in __import__("os").getloadavg()]


def merge(path: Path, doc: dict) -> None:
    """Write ``doc``'s keys into the results file, keeping what it does not replace; new
    ``thread_rows`` are added to the old (each carries its build, date and load: a row measured
    on a machine other sessions load is kept beside a quieter one, not overwritten)."""
    old = json.loads(path.read_text()) if path.exists() else {}
    if "thread_rows" in doc:
        doc["thread_rows"] = old.get("thread_rows", []) + doc["thread_rows"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**old, **doc}, indent=2) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--hours", type=float, default=24.0, help="TCL time per events run")
    ap.add_argument("--baseline-hours", type=float, default=2.0, help="TCL time per stepped run")
    ap.add_argument("--control-steps", type=float, nargs="+", default=[10.0, 60.0],
                    help="control tick(s) h, s: the event engine's cost is per tick, the baseline's per sample")
    ap.add_argument("--mem-hours", type=float, default=1.0, help="TCL time of the (untimed) peak-memory runs")
    ap.add_argument("--laws", nargs="+", default=["da", "hysteresis"], choices=["da", "hysteresis"])
    ap.add_argument("--out", default=str(RESULTS / "simulator.json"))
    ap.add_argument("--threads-only", action="store_true",
                    help="only the thread rows (1 vs 2 threads at --ratio-n, the --big-n run), merged into --out")
    ap.add_argument("--ratio-n", type=int, default=100_000, help="N of the 1-vs-2-thread rows")
    ap.add_argument("--ratio-hours", type=float, default=24.0, help="TCL time of the 1-vs-2-thread rows")
    ap.add_argument("--ratio-laws", nargs="+", default=["da", "hysteresis"], choices=["da", "hysteresis"])
    ap.add_argument("--big-n", type=int, default=1_000_000, help="N of the all-threads DA row (0: none)")
    ap.add_argument("--big-hours", type=float, default=24.0, help="TCL time of the all-threads DA row")
    ap.add_argument("--note", default="", help="a note every thread row of this run carries")
    args = ap.parse_args()
    if kernels.AVAILABLE:
        kernels.load()   # loaded in this process: every events run below uses them (kernels.worth_it)
    timed(scenario("da", 100, 0.1, "events", 10.0))          # compile / load the kernels: not timed
    timed(scenario("hysteresis", 100, 0.1, "events", 10.0))
    if args.threads_only:
        if not kernels.AVAILABLE:
            raise SystemExit("the thread rows need the compiled kernels (numba, the [sim] extra)")
        rows = thread_rows(args.ratio_n, args.ratio_hours, args.big_n, args.big_hours, args.ratio_laws)
        merge(Path(args.out), {"thread_rows": [{**r, "note": args.note} if args.note else r for r in rows],
                               "thread_targets": {"speedup_2_threads_min_for_n_ge_100000": 1.7,
                                                  "da_n_1e6_24h_h10_wall_s_max": 120.0}})
        print(f"wrote {args.out}")
        return
    rows = []
    for law, n, cs in [(law, n, cs) for cs in args.control_steps for law in args.laws for n in args.sizes]:
        prov = row_start()
        w_ev, mem_ev, res_ev = timed(scenario(law, n, args.hours, "events", cs))
        w_np, _, res_np = timed(scenario(law, n, args.baseline_hours, "events", cs), compiled=False)
        w_st, mem_st, res_st = timed(scenario(law, n, args.baseline_hours, "stepped", cs))
        mem_ev = peak_mib(scenario(law, n, args.mem_hours, "events", cs))
        mem_st = peak_mib(scenario(law, n, args.mem_hours, "stepped", cs))
        steps_ev = n * res_ev.p_agg.size
        steps_st = n * res_st.p_agg.size
        # same physics: the events run's first baseline-hours equal the stepped run
        k = res_st.p_agg.size
        agree = float(np.mean(np.abs(res_ev.p_agg[:k] - res_st.p_agg) < 1e-6))
        agree_np = float(np.mean(np.abs(res_ev.p_agg[:k] - res_np.p_agg) < 1e-6))
        row = {"law": law, "n": n, "control_step_s": cs, "events_hours": args.hours, "stepped_hours": args.baseline_hours,
               "events_kernel": res_ev.metrics["events_kernel"],
               "events_tcl_steps_per_s": steps_ev / w_ev, "stepped_tcl_steps_per_s": steps_st / w_st,
               "events_numpy_tcl_steps_per_s": steps_st / w_np,
               "speedup_vs_stepped": (steps_ev / w_ev) / (steps_st / w_st),
               "speedup_vs_events_numpy": (steps_ev / w_ev) / (steps_st / w_np),
               "events_wall_s": w_ev, "stepped_wall_s": w_st, "events_numpy_wall_s": w_np,
               "events_peak_MiB": mem_ev, "stepped_peak_MiB": mem_st,
               "samples_identical_frac": agree, "samples_identical_frac_vs_events_numpy": agree_np, **prov}
        rows.append(row)
        print(f"{law:10s} N={n:>6d} h={cs:g}s  events[{row['events_kernel']}] {row['events_tcl_steps_per_s']:.3g} "
              f"steps/s ({w_ev:.1f} s, {mem_ev:.0f} MiB)  numpy events {row['events_numpy_tcl_steps_per_s']:.3g}  "
              f"stepped {row['stepped_tcl_steps_per_s']:.3g} ({w_st:.1f} s)  speed-up "
              f"{row['speedup_vs_stepped']:.1f}x  identical samples {agree:.4f}/{agree_np:.4f}  "
              f"load {prov['loadavg'][0]}{' OVERLOADED' if prov['overloaded'] else ''}", flush=True)
    naive_prov = row_start()
    nv = naive_rate()
    print(f"naive per-agent Python loop (DA, N=200): {nv:.3g} TCL-steps/s")
    out = {"benchmark": "simulator", "machine": {"platform": platform.platform(), "processor": platform.processor(),
                                                 "python": platform.python_version(), "numpy": np.__version__,
                                                 "cpus": __import__("os").cpu_count()},
           "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "rows": rows, "naive_python_tcl_steps_per_s": nv, "naive_python": naive_prov,
           "targets": {"da_h10": {"events_tcl_steps_per_s_min": {"1000": 3e7, "10000": 1e8, "100000": 1e8},
                                  "speedup_vs_stepped_min_for_n_ge_10000": 3.0, "samples_identical_frac": 1.0}}}
    merge(Path(args.out), out)   # the thread rows of a --threads-only run are kept
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
