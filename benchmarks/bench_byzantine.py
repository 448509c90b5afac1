"""Hostile participants, with and without the defences: the shipped ``fleet_byzantine.toml`` and
``fleet_byzantine_hosts.toml``.

    .venv/bin/python benchmarks/bench_byzantine.py [--runs 1] [--variants defended,undefended]
                                                   [--scenarios fleet_byzantine,fleet_byzantine_hosts]
                                                   [--out FILE] [--keep DIR]

Runs each shipped scenario (``fleet_byzantine``: 300 agents regulating PJM RegD, 15 of them
hostile inside their own processes: inflate, totals, rounds, silent, replay; three commands of a
leaked key under a far-future sequence; gossip loss; a killed worker. ``fleet_byzantine_hosts``:
150 agents on three host-transport workers, one compromised: impersonation and replay; an honest
worker killed) as shipped (``defended``) and with ``[consensus.defences] enabled = false``
(``undefended``: every neighbour trusted and host grants not verified, as on fc00487),
one fleet at a time, and writes ``benchmarks/results/byzantine.json``: per run the variant, every
checker's verdict, the regulation composite, the honest agents' largest consensus error against
the honest mean, P_agg's largest excursion from the baseline in committed capacities, the
agents' defence counters summed (drops by reason, quarantines, fallbacks, anchored ticks), wall
time, and the provenance (commit, date, load average). The file is rewritten after every run.
Exit code 0 iff every defended run passed every checker.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path

from provenance import row_start

from tclfleet.fleet.run import run_fleet
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.sim.scenario import read_toml

RESULTS = Path(__file__).parent / "results"
SCENARIOS = Path(__file__).parent.parent / "tclfleet" / "scenarios"
COUNTERS = ("drop_mass_bound", "drop_round_future", "drop_round_budget", "drop_seq_future", "drop_drift",
            "drop_implausible", "drop_quarantined", "nbr_quarantined", "nbr_silent", "reg_fallback",
            "reg_share_capped", "reg_n_mismatch", "reg_base_diluted", "reg_ticks", "f_anchored", "cmd_rejected_future", "byz_frames",
            "byz_impersonated", "drop_impersonated", "byz_replayed", "cmd_rejected_replayed", "sig_rejected_replayed")


def variant(raw: dict, name: str) -> dict:
    raw = copy.deepcopy(raw)
    if name == "undefended":
        raw.setdefault("consensus", {}).setdefault("defences", {})["enabled"] = False
        raw["name"] = raw["name"] + "_undefended"
    return raw


def measure(scenario: str, name: str, index: int, keep: Path | None) -> dict:
    prov = row_start(quiet_s=20.0)   # the load a run before left drains; the row records the rest
    path = SCENARIOS / f"{scenario}.toml"
    sc = parse_fleet_scenario(variant(read_toml(path), name), str(path))
    with tempfile.TemporaryDirectory() as d:
        out_dir = (keep / f"{scenario}-{name}-{index}") if keep else Path(d) / "run"
        t = time.perf_counter()
        ok, out = run_fleet(sc, out_dir, progress=False, overwrite=keep is not None)
        wall = time.perf_counter() - t
        verdicts = {v["name"]: v for v in json.loads((out / "verdicts.json").read_text())["verdicts"]}
        from coordinator.store import TelemetryStore
        totals = dict.fromkeys(COUNTERS, 0)
        with TelemetryStore(out / "history.sqlite", readonly=True) as st:
            rid = st.run()["id"]
            last: dict[str, dict] = {}
            for r in st.iter_telemetry(rid):
                last[r["agent"]] = r["cnt"]
        for cnt in last.values():
            for k in COUNTERS:
                totals[k] += int(cnt.get(k, 0))
    det = lambda k: verdicts.get(k, {}).get("details", {})  # noqa: E731
    return {"scenario": scenario, "variant": name, "run": index, "n": sc.n, "passed": ok,
            "verdicts": {k: {"passed": v["passed"], "summary": v["summary"]} for k, v in verdicts.items()},
            "composite": det("regulation").get("composite"),
            "honest_consensus_max_rel_err": det("byzantine").get("consensus_max_rel_err"),
            "raw_estimate_max_rel_err": det("byzantine").get("raw_estimate_max_rel_err"),
            "raw_estimate_median_rel_err": det("byzantine").get("raw_estimate_median_rel_err"),
            "max_excursion_cap": det("byzantine").get("max_excursion_cap"),
            "max_deviation_cap": det("byzantine").get("max_deviation_cap"),
            "honest_outside_comfort": len(det("byzantine").get("honest_outside_comfort", [])),
            "locked_out": len(det("byzantine").get("locked_out", [])),
            "dead_kept_present": len(det("byzantine").get("dead_kept_present", [])),
            "membership_judged": det("byzantine").get("membership_judged"),
            "hostile": det("byzantine").get("hostile"), "counters": totals, "wall_s": round(wall, 1),
            **prov, "load_end": round(float(open("/proc/loadavg").read().split()[0]), 2)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--runs", type=int, default=1, help="runs of each variant (default 1)")
    ap.add_argument("--variants", default="defended,undefended", help="comma-separated: defended, undefended")
    ap.add_argument("--scenarios", default="fleet_byzantine,fleet_byzantine_hosts",
                    help="comma-separated shipped scenarios (default both)")
    ap.add_argument("--out", type=Path, default=RESULTS / "byzantine.json", help="result file (JSON)")
    ap.add_argument("--keep", type=Path, default=None, help="keep each run folder under this directory")
    a = ap.parse_args(argv)
    names = [v.strip() for v in a.variants.split(",") if v.strip()]
    scens = [s.strip() for s in a.scenarios.split(",") if s.strip()]
    bad = [v for v in names if v not in ("defended", "undefended")] + [
        s for s in scens if not (SCENARIOS / f"{s}.toml").is_file()]
    if bad or a.runs < 1 or not scens:
        print(f"bench_byzantine: --variants takes defended and/or undefended, --scenarios shipped scenario names, "
              f"--runs >= 1 (got {a.variants!r}, {a.scenarios!r}, {a.runs})", file=sys.stderr)
        return 2
    rows = []
    for i in range(a.runs):
        for s, v in ((s, v) for s in scens for v in names):
            row = measure(s, v, i, a.keep)
            rows.append(row)
            print(f"{s} {v} #{i}: passed={row['passed']} composite={row['composite']} "
                  f"consensus={row['honest_consensus_max_rel_err']} excursion={row['max_excursion_cap']} "
                  f"load {row.get('load_start')}->{row['load_end']}", flush=True)
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps({"benchmark": "byzantine", "scenarios": scens, "rows": rows},
                                        indent=1) + "\n")
    return 0 if all(r["passed"] for r in rows if r["variant"] == "defended") else 1


if __name__ == "__main__":
    sys.exit(main())
