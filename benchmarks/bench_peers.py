"""Peers side by side: one hysteresis workload in GridLAB-D, a plain numpy loop and tclfleet.

    .venv/bin/python benchmarks/bench_peers.py [--sizes 1000 10000] [--hours 24] [--hours-at 10000=2]
                                               [--no-gridlabd] [--ticks 100 10]

The workload: N air conditioners under their own thermostat (eq. (1), no control law), P = 1.66 kW,
set point 24 °C, deadband 2 °C, ambient 32 °C, natural cycles (f, d) drawn uniformly in Case 2's
ranges f ∈ [0.0026, 0.0036] Hz, d ∈ [0.4812, 0.5354] and (R, C) derived from them
(:func:`edge_agent.law.rc_from_cycle`); initial temperatures uniform in the deadband, initial
switch ON with probability d; the aggregate HVAC power P_agg at every 1 s for ``--hours`` hours.
All three tools run in this invocation, each as its own process, timed from spawn to exit
(start-up, model build, run and output included — "whole process against whole process"), in
wall time and in CPU time (user + system of the process and those it waited for: on a machine
shared with other work the CPU time is the steadier figure):

* **GridLAB-D** 6.0 through the PyPI ``gridlabd`` package (the ``[peers]`` extra;
  ``benchmarks/peers/run_gridlabd.py``): one ``house`` object per TCL and a ``collector`` of
  ``sum(hvac_load)`` over ``class=house`` every 1 s. Skipped, with a message, when the package is
  not installed (or with ``--no-gridlabd``).
* **numpy loop** (``benchmarks/peers/numpy_loop.py``): every TCL every second, then ``np.savetxt``.
* **tclfleet**: ``tclfleet simulate --no-plots`` of the same fleet (``law = "hysteresis"``, the
  event engine, a 100 s tick — a thermostat has no control tick, the tick only batches samples;
  every ON and OFF run of this fleet lasts ≥ 129 s and the event engine accepts ticks up to 0.9 ×
  that, so at most one switch falls in a tick; ``metrics.json`` must say ``"engine": "events"``), writing
  its run folder's data (metrics.json, power.csv, frequency.csv, tcl_sample.csv, scenario.toml) —
  data files, as the two peers write. The row ``tclfleet+plots`` is the same command with its PNG
  plots (matplotlib's import and rendering, ~0.9 s of a process here). numba's compiled kernels are
  cached on disk by an untimed warm-up run first, as after any earlier run (and are loaded only by
  runs long enough to pay for it, ``tclfleet.sim.kernels.worth_it``). Rows ``tclfleet@<t>s`` run
  the same fleet at the other ``--ticks`` (default a 10-s tick beside the 100-s one): the numpy
  event engine then advances several ticks a pass (``tclfleet.sim.hysteresis_events``), so a short
  tick costs what a long one does.

Mapping of eq. (1) onto GridLAB-D's house (ETP) model, per TCL:

* eq. (1) in energy form is ``C dT/dt = (Ta − T)/R − s P`` (C in kWh/°C, R in °C/kW, P in kW).
  The house's ETP model is two nodes, air (``air_heat_capacity`` Ca) and mass (``mass_heat_capacity``
  Cm, coupled by ``mass_heat_coeff`` Hm), the air node losing ``UA (T_air − T_out)``. With
  ``UA = 1/R``, ``Ca = 0.99 C``, ``Cm = 0.01 C`` and ``Hm = Cm / 1 s`` the mass follows the air
  within ~1 s and the house is eq. (1) with capacity C (to ~1 % of it in the mass node's lag).
  Units: GridLAB-D works in BTU, °F and hours; ``1 kW = 3412 BTU/h`` (GridLAB-D's own factor, so
  that ``hvac_load`` reads P exactly), a temperature *difference* of 1 °C = 1.8 °F:
  ``UA = 3412 / (1.8 R)`` BTU/(h·°F), ``C_BTU = 3412 C / 1.8`` BTU/°F. The factor cancels in the
  time constant ``C/UA = R C`` h and in the duty ``UA ΔT / Q = ΔT / (P R)``.
* cooling: ``design_cooling_capacity = 3412 P`` BTU/h, ``cooling_COP = 1`` with the capacity and
  COP curves ``FLAT`` (no outdoor-temperature derating), ``use_latent_heat FALSE``, no fan
  (``fan_type NONE``), no heating, no auxiliary: the compressor removes exactly P and draws P
  (tclfleet's η = 1). No solar (``include_solar_quadrant NONE``, a static climate with zero
  irradiance) and no end uses (``implicit_enduses NONE``): the only heat gain is the envelope's.
* thermostat: ``cooling_setpoint`` Ts and ``thermostat_deadband`` δ (in °F): GridLAB-D cools
  above Ts + δ/2 and stops below Ts − δ/2, eq. (1)'s hysteresis. Ambient: a ``climate`` object
  held at Ta. Initial air and mass temperature T0, ``system_mode`` COOL where s0 = 1.
* ``#set threadcount=1``, and ``OMP/OPENBLAS/MKL/NUMBA_NUM_THREADS=1`` in every tool's
  environment: every tool on one core.

GridLAB-D's time step is event driven; the 1 s collector makes it visit every second, which is
the workload (P_agg at 1 s). The check: each tool's mean duty cycle (mean P_agg / Σ P over the run)
agrees with tclfleet's within 2 %, printed per row. At N = 10,000 the horizon is ``--hours-at``
(default 2 h for all three tools) when GridLAB-D runs, because its 24 h would take ~50 min here
(261 s for 2 h, measured).

Rows carry commit, date and load average at their start (``provenance.row_start``). Writes
benchmarks/results/peers.json and benchmarks/results/peers.md (docs/benchmarks.md's table: docs/gen_tables.py).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from provenance import row_start

from tclfleet.sim.population import build_fleet
from tclfleet.sim.scenario import parse_scenario

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
BTUH_PER_KW = 3412.0     # GridLAB-D's kW ↔ BTU/h factor
F_PER_C = 1.8            # a temperature difference of 1 °C in °F
MASS_FRACTION = 0.01     # share of C in the ETP mass node
MASS_LAG_S = 1.0         # Cm / Hm: how closely the mass node follows the air
DUTY_TOLERANCE = 0.02    # relative agreement of mean duty cycles


def workload(n: int, hours: float, seed: int = 1, tick_s: float = 100.0) -> dict:
    """The tclfleet scenario of the workload (the other tools get the fleet it draws); ``tick_s``
    batches its samples (a thermostat has no control tick)."""
    return {
        "name": f"peers_hysteresis_{n}", "seed": seed,
        "fleet": {"n": n, "law": "hysteresis", "P": 1.66, "Ts": 24.0, "delta": 2.0, "Ta": 32.0,
                  "f": [0.0026, 0.0036], "d": [0.4812, 0.5354]},
        # lock_gain is the DA law's (unused by a thermostat); the file check wants lock_gain · h ≤ 1
        "control": {"lock_gain": 0.005},
        "time": {"duration": hours * 3600.0, "dt": 1.0, "control_step": tick_s, "output_every": 600.0,
                 "steady_after": 0.0, "engine": "events"},
        "output": {"sample_tcls": 20},
    }


def draw_fleet(raw: dict) -> dict:
    """Parameters and initial state exactly as :func:`tclfleet.sim.population.simulate` draws them."""
    sc = parse_scenario(raw)
    rng = np.random.default_rng(sc.seed)
    p = build_fleet(sc, rng)
    T0 = rng.uniform(p.Tmin, p.Tmax)
    s0 = (rng.random(sc.n) < p.d).astype(np.int8)
    return {"R": p.R, "C": p.C, "P": p.P, "Ta": p.Ta, "Tmin": p.Tmin, "Tmax": p.Tmax, "Ts": p.Ts,
            "delta": p.delta, "T0": T0, "s0": s0, "steps": int(round(sc.duration / sc.dt)), "dt": sc.dt}


def toml(raw: dict) -> str:
    from tclfleet.sim.output import _toml_dump

    return _toml_dump(raw)


def glm(fl: dict, hours: float) -> str:
    """The GridLAB-D model of the fleet (see the module docstring for the mapping)."""
    def f_abs(c):       # °C → °F (absolute)
        return c * F_PER_C + 32.0
    stop = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(1593561600 + hours * 3600.0))
    lines = ["#set threadcount=1", "clock {", "  timezone UTC0;", "  starttime '2020-07-01 00:00:00';",
             f"  stoptime '{stop}';", "}", "module residential { implicit_enduses NONE; }", "module tape;",
             "module climate;",
             f"object climate {{ name ambient; temperature {f_abs(float(fl['Ta'][0])):.4f}; solar_direct 0; "
             "solar_diffuse 0; solar_global 0; humidity 50; }"]
    if np.ptp(fl["Ta"]) > 0:
        raise ValueError("one climate object: the workload's ambient must be uniform")
    for i in range(fl["R"].size):
        ua = BTUH_PER_KW / (F_PER_C * fl["R"][i])
        cap = BTUH_PER_KW * fl["C"][i] / F_PER_C
        cm = MASS_FRACTION * cap
        T0 = f_abs(fl["T0"][i])
        lines.append(
            f"object house {{ name h{i}; floor_area 1500; heating_system_type NONE; cooling_system_type ELECTRIC; "
            "auxiliary_system_type NONE; fan_type NONE; cooling_cap_curve FLAT; cooling_cop_curve FLAT; "
            "use_latent_heat FALSE; latent_load_fraction 0; window_wall_ratio 0; include_solar_quadrant NONE; "
            f"cooling_setpoint {f_abs(fl['Ts'][i]):.6f}; thermostat_deadband {fl['delta'][i] * F_PER_C:.6f}; "
            f"design_cooling_capacity {BTUH_PER_KW * fl['P'][i]:.6f}; cooling_COP 1.0; UA {ua:.8g}; "
            f"air_heat_capacity {(1 - MASS_FRACTION) * cap:.8g}; mass_heat_capacity {cm:.8g}; "
            f"mass_heat_coeff {cm * 3600.0 / MASS_LAG_S:.8g}; air_temperature {T0:.6f}; mass_temperature {T0:.6f}; "
            f"system_mode {'COOL' if fl['s0'][i] else 'OFF'}; }}")
    lines.append('object collector { group "class=house"; property sum(hvac_load); interval 1; file gld_power.csv; }')
    return "\n".join(lines) + "\n"


def run(cmd: list[str], cwd: Path) -> tuple[float, float, subprocess.CompletedProcess]:
    """Wall time of a whole process, spawn to exit, and the CPU time (user + system) it and every
    process it waited for used (GridLAB-D's wrapper runs the model in a worker process)."""
    env = os.environ | {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                         "NUMBA_NUM_THREADS")}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise RuntimeError(f"{cmd[:3]} exited {r.returncode}: {r.stderr[-2000:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), r


def column(path: Path, col: int) -> np.ndarray:
    """One numeric column of a CSV (header lines and GridLAB-D's ``#`` comments skipped)."""
    vals = []
    for ln in path.read_text().splitlines():
        if ln and not ln.startswith("#"):
            try:
                vals.append(float(ln.split(",")[col]))
            except ValueError:       # the header row
                pass
    return np.array(vals)


def measure(n: int, hours: float, gridlabd: bool, tmp: Path, ticks: list[float] = (100.0,)) -> list[dict]:
    raw = workload(n, hours, tick_s=ticks[0])
    fl = draw_fleet(raw)
    total_p = float(fl["P"].sum())
    d = tmp / f"n{n}"
    d.mkdir()
    (d / "scenario.toml").write_text(toml(raw))
    np.savez(d / "fleet.npz", **fl)
    py = sys.executable
    rows = []

    def row(tool, timing, p, **extra):
        wall, cpu = timing[:2]
        duty = float(np.mean(p) / total_p)
        r = {"tool": tool, "n": n, "hours": hours, "wall_s": wall, "cpu_s": cpu, "samples": int(p.size),
             "mean_duty": duty, **extra}
        rows.append(r)
        print(f"  {tool:14s} N={n:>6d} {hours:g} h  wall {wall:8.2f} s  cpu {cpu:8.2f} s  mean duty {duty:.5f}  "
              f"load {r['loadavg'][0]}{' OVERLOADED' if r['overloaded'] else ''}", flush=True)
        return r

    runs = [("tclfleet", ["--no-plots"], ticks[0]), ("tclfleet+plots", [], ticks[0])]
    runs += [(f"tclfleet@{t:g}s", ["--no-plots"], t) for t in ticks[1:]]
    for tool, extra, tick in runs:
        (d / "scenario.toml").write_text(toml(workload(n, hours, tick_s=tick)))
        prov = row_start()
        timing = run([py, "-m", "tclfleet.cli", "simulate", "scenario.toml", "-o", "run", "--no-progress",
                      "--overwrite", *extra], d)
        met = json.loads((d / "run" / "metrics.json").read_text())
        if met["engine"] != "events":
            raise RuntimeError(f"tclfleet fell back to the {met['engine']} engine: the tick is too long for this fleet")
        row(tool, timing, column(d / "run" / "power.csv", 1), command=" ".join(["tclfleet simulate", *extra]),
            engine=met["engine"], events_kernel=met.get("events_kernel"), tick_s=tick, **prov)
    prov = row_start()
    timing = run([py, str(HERE / "peers" / "numpy_loop.py"), "fleet.npz", "numpy_power.csv"], d)
    row("numpy", timing, column(d / "numpy_power.csv", 1), command="benchmarks/peers/numpy_loop.py",
        loop_only_s=json.loads(timing[2].stdout)["loop_s"], **prov)
    if gridlabd:
        (d / "model.glm").write_text(glm(fl, hours))
        prov = row_start()
        timing = run([py, str(HERE / "peers" / "run_gridlabd.py"), "model.glm"], d)
        row("gridlabd", timing, column(d / "gld_power.csv", 1), command="benchmarks/peers/run_gridlabd.py (gridlabd "
            f"{_version('gridlabd')}, house + collector every 1 s)", **prov)
    ref = next(r for r in rows if r["tool"] == "tclfleet")
    for r in rows:
        r["duty_rel_diff_vs_tclfleet"] = r["mean_duty"] / ref["mean_duty"] - 1.0
        r["duty_agrees"] = abs(r["duty_rel_diff_vs_tclfleet"]) <= DUTY_TOLERANCE
        r["wall_ratio_vs_tclfleet"] = r["wall_s"] / ref["wall_s"]
        r["cpu_ratio_vs_tclfleet"] = r["cpu_s"] / ref["cpu_s"]
        print(f"  {r['tool']:14s} duty {r['duty_rel_diff_vs_tclfleet']:+.3%} vs tclfleet "
              f"({'agrees' if r['duty_agrees'] else 'DISAGREES'} within {DUTY_TOLERANCE:.0%}), "
              f"{r['wall_ratio_vs_tclfleet']:.1f}x tclfleet's wall time, {r['cpu_ratio_vs_tclfleet']:.1f}x its CPU time",
              flush=True)
    return rows


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


def table(rows: list[dict]) -> str:
    others = sorted({r["tool"] for r in rows if r["tool"].startswith("tclfleet@")}, key=lambda k: -float(k[9:-1]))
    out = ["| N, hours | GridLAB-D | numpy loop | tclfleet simulate --no-plots | with plots | "
           + "".join(f"at a {k[9:-1]}-s tick | numpy / it | " for k in others)
           + "GridLAB-D / tclfleet | numpy / tclfleet | mean duty GLD / numpy / tclfleet | load avg at start |",
           "|---|---|---|---|---|" + "---|---|" * len(others) + "---|---|---|---|"]
    for n in sorted({r["n"] for r in rows}):
        by = {r["tool"]: r for r in rows if r["n"] == n}
        t = by["tclfleet"]

        def cell(tool, by=by):
            r = by.get(tool)
            return "—" if r is None else f"{r['wall_s']:.2f} s ({r['cpu_s']:.2f})" + (" ⚠" if r["overloaded"] else "")

        def ratio(tool, by=by):
            r = by.get(tool)
            if r is None:
                return "—"
            w, c = r["wall_ratio_vs_tclfleet"], r["cpu_ratio_vs_tclfleet"]
            return f"{w:.0f}× ({c:.0f}×)" if w >= 10 else f"{w:.2f}× ({c:.2f}×)"
        duties = " / ".join("—" if k not in by else f"{by[k]['mean_duty']:.4f}" for k in ("gridlabd", "numpy", "tclfleet"))
        loads = ", ".join(f"{by[k]['loadavg'][0]:.2f}" for k in ("gridlabd", "numpy", "tclfleet") if k in by)
        def vs_numpy(tool, by=by):
            r, q = by.get(tool), by.get("numpy")
            return "—" if r is None or q is None else f"{q['wall_s'] / r['wall_s']:.2f}× ({q['cpu_s'] / r['cpu_s']:.2f}×)"
        at = "".join(f"{cell(k)} | {vs_numpy(k)} | " for k in others)
        out.append(f"| {n:,}, {t['hours']:g} h | {cell('gridlabd')} | {cell('numpy')} | {cell('tclfleet')} "
                   f"(tick {t.get('tick_s', 100.0):g} s) | {cell('tclfleet+plots')} | {at}{ratio('gridlabd')} | "
                   f"{ratio('numpy')} | {duties} | {loads} |")
    out.append("\nWall time of the whole process (its CPU time, user + system, in brackets; ratios likewise). "
               "⚠: the 1-min load average at the row's start exceeded the core count (other sessions share "
               "the machine). Load averages listed GridLAB-D, numpy, tclfleet.")
    return "\n".join(out) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--hours-at", nargs="*", default=["10000=2"], metavar="N=H",
                    help="a shorter horizon for all three tools at this N when GridLAB-D runs (default 10000=2)")
    ap.add_argument("--no-gridlabd", action="store_true", help="skip GridLAB-D even if installed")
    ap.add_argument("--ticks", type=float, nargs="+", default=[100.0, 10.0], metavar="S",
                    help="tclfleet's tick lengths, s (the first is the reference row; default 100 10)")
    ap.add_argument("--out", default=str(RESULTS / "peers.json"))
    args = ap.parse_args()
    gld = not args.no_gridlabd and importlib.util.find_spec("gridlabd") is not None
    if not gld:
        print("GridLAB-D skipped: " + ("--no-gridlabd" if args.no_gridlabd else
              "the gridlabd package is not installed (pip install -e '.[peers]')"), flush=True)
    short = {int(k): float(v) for k, v in (x.split("=") for x in args.hours_at)}
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        warm = tmp / "warm"
        warm.mkdir()
        (warm / "s.toml").write_text(toml(workload(100, 0.2)))
        run([sys.executable, "-m", "tclfleet.cli", "simulate", "s.toml", "-o", "r", "--no-progress"], warm)
        for n in args.sizes:
            hours = short.get(n, args.hours) if gld else args.hours
            rows += measure(n, hours, gld, tmp, args.ticks)
    out = {"benchmark": "peers", "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "machine": {"platform": platform.platform(), "python": platform.python_version(),
                       "numpy": np.__version__, "cpus": os.cpu_count()},
           "workload": workload(0, args.hours)["fleet"] | {"dt_s": 1.0, "n": args.sizes},
           "duty_tolerance": DUTY_TOLERANCE, "gridlabd": _version("gridlabd") if gld else None,
           "rows": rows, "targets": {"gridlabd_over_tclfleet_at_1000_min": 1000.0,   # issue 30
                                     "numpy_over_tclfleet_every_tick_min": 1.0}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")
    md = Path(args.out).with_suffix(".md")
    md.write_text(table(rows))
    print(table(rows))
    print(f"wrote {args.out} and {md}")


if __name__ == "__main__":
    main()
