"""Firmware budget on the Arduino Uno (ATmega328P, 16 MHz, 32 KB flash, 2 KB SRAM).

    .venv/bin/python benchmarks/bench_firmware.py

* flash and static SRAM from avr-size; peak SRAM (stack included) from the firmware's stack
  painting, read over the serial protocol after every handler ran;
* control-loop cost in CPU cycles, measured exactly in simavr from the BUSY pin (D12 high while
  a control tick is computed): standalone (4 agents x 5 samples per 50 ms tick) and bridged
  (the 6-agent x 10-sample case-1 vector);
* golden-vector mismatch counts: host float32 / float64 builds and the emulated AVR;
* emulator speed (simulated seconds per wall second).

Results print and go to benchmarks/results/firmware.json.
"""

from __future__ import annotations

import json
import platform
import statistics
import subprocess
import time
from pathlib import Path

from tclfleet.firmware import GOLDEN_DIR, build, golden
from tclfleet.firmware import protocol as pr
from tclfleet.firmware.emulator import F_CPU, Emulator, busy_windows

RESULTS = Path(__file__).parent / "results"
VECTORS = ["da_hardware4", "da_case1_small"]


def summary(c: list[int]) -> dict:
    return {"n": len(c), "min": min(c), "median": int(statistics.median(c)), "max": max(c)}


def main() -> None:
    elf = build.build_firmware()
    mem = build.memory_usage(elf)
    out: dict = {"machine": platform.machine(), "mcu": "atmega328p", "f_cpu_hz": F_CPU,
                 "memory": {k: v for k, v in mem.items() if k != "sections"}}

    # golden vectors on the host
    host = {}
    for real in ("float", "double"):
        exe = build.build_host(f"host/golden_{real}")
        for name in VECTORS:
            vec = golden.load(GOLDEN_DIR / f"{name}.json")
            r = subprocess.run([str(exe)], input=golden.write_inputs(vec), capture_output=True, text=True, check=True)
            got, _ = golden.parse_host_output(r.stdout, len(vec["tcls"]), vec["config"]["samples_per_tick"])
            host[f"{name}/{real}"] = golden.compare(golden.expected_samples(vec), got).as_dict()
    out["golden_host"] = host

    # standalone run: the paper's 18 s sequence
    t0 = time.perf_counter()
    with Emulator(elf, sim_seconds=18.3) as emu:
        emu.wait(timeout=300)
    wall = time.perf_counter() - t0
    sa = [b - a for a, b in busy_windows(emu.events)]
    period = int(0.05 * F_CPU)
    out["standalone_tick_cycles"] = {**summary(sa), "agents": 4, "samples_per_tick": 5, "tick_period_cycles": period,
                                     "cpu_load_max": max(sa) / period,
                                     "cycles_per_agent_sample_median": statistics.median(sa) / 20}
    out["emulator"] = {"simulated_s": emu.end_ns / 1e9, "wall_s": wall, "speed_x": emu.end_ns / 1e9 / wall}

    # bridged: golden vectors inside the AVR, compute cycles of the 6 x 10 vector
    avr = {}
    with Emulator(elf) as emu:
        with emu.open() as ser:
            link = pr.BoardLink(ser)
            time.sleep(0.3)
            link.ping()
            for name in VECTORS:
                vec = golden.load(GOLDEN_DIR / f"{name}.json")
                link.load_vector(vec)
                masks = [link.tick(tk["t"], tk["alpha"], tk["f"], flags=pr.TICK_FLAG_NO_LEDS).samples
                         for tk in vec["ticks"]]
                got = golden.samples_from_masks(masks, len(vec["tcls"]))
                avr[name] = golden.compare(golden.expected_samples(vec), got).as_dict()
                n_ticks = len(vec["ticks"])
            # the bridge's path: one agent per TICK_ONE (hardware4 TCL 0, 5 samples)
            hw = golden.load(GOLDEN_DIR / "da_hardware4.json")
            link.load_vector(hw)
            for q in range(50):
                link.tick_one(0, "law", q * 0.05, 0.0, 1.0, 0, flags=pr.TICK_FLAG_NO_LEDS)
            stats = link.stats()
    br = [b - a for a, b in busy_windows(emu.events)]
    one, case1 = br[-50:], br[-50 - n_ticks:-50]     # the last ticks of the session, in order
    out["golden_avr"] = avr
    out["bridged_tick_cycles"] = {**summary(case1), "agents": 6, "samples_per_tick": 10,
                                  "cycles_per_agent_sample_median": statistics.median(case1) / 60}
    out["tick_one_cycles"] = {**summary(one), "agents": 1, "samples_per_tick": 5}
    out["sram_peak_bytes"] = 2048 - stats["sram_untouched"]
    out["sram_peak_frac"] = out["sram_peak_bytes"] / 2048

    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "firmware.json").write_text(json.dumps(out, indent=1) + "\n")
    m = out["memory"]
    print(f"flash {m['flash_bytes']} B ({100 * m['flash_frac']:.1f} %), SRAM static {m['sram_static_bytes']} B "
          f"({100 * m['sram_static_frac']:.1f} %), peak incl. stack {out['sram_peak_bytes']} B "
          f"({100 * out['sram_peak_frac']:.1f} %)")
    s = out["standalone_tick_cycles"]
    print(f"standalone tick (4 x 5): median {s['median']} cycles, max {s['max']} of {period} "
          f"({100 * s['cpu_load_max']:.1f} % CPU); {s['cycles_per_agent_sample_median']:.0f} cycles/agent-sample")
    b = out["bridged_tick_cycles"]
    print(f"bridged tick (6 x 10): median {b['median']} cycles ({b['median'] / F_CPU * 1e3:.2f} ms)")
    print(f"bridge TICK_ONE (1 x 5): median {out['tick_one_cycles']['median']} cycles")
    for k, v in {**{f"host {k}": v for k, v in host.items()}, **{f"avr {k}": v for k, v in avr.items()}}.items():
        print(f"golden {k}: {v['mismatches']} / {v['samples']} samples differ")
    print(f"emulator: {out['emulator']['speed_x']:.1f}x real time")


if __name__ == "__main__":
    main()
