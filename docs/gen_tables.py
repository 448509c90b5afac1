"""The docs' figure tables, generated from the benchmark results: every block of a Markdown file between
``<!-- figures: <file>.json#<table> -->`` and ``<!-- /figures -->`` is the table ``<table>`` rendered from
``benchmarks/results/<file>.json``, followed by the commit(s) and date(s) its rows came from.

    python docs/gen_tables.py            # rewrite the blocks of README.md and docs/*.md
    python docs/gen_tables.py --check    # exit 1 if a block is stale or names an unknown table (tests/test_docs.py)
    python docs/gen_tables.py --list     # the tables it knows
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from tclbase.schema.docs import refresh

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
_BLOCK = re.compile(r"(<!-- figures: (?P<name>[\w.]+#\w+) -->\n)(?P<body>.*?)(<!-- /figures -->)", re.S)

Table = Callable[[dict], tuple[list[str], list[list[str]], list[dict]]]
TABLES: dict[str, Table] = {}


def table(name: str):
    def register(fn: Table) -> Table:
        TABLES[name] = fn
        return fn
    return register


def doc_files(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


# ---- provenance ------------------------------------------------------------------------------------------


@functools.cache
def _commit_date(commit: str) -> str:
    """The committer date of ``commit`` (its leading hash; ``-dirty`` and notes stripped), or ''."""
    sha = re.match(r"[0-9a-f]{7,40}", commit or "")
    if not sha:
        return ""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "show", "-s", "--format=%cs", sha.group(0)],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def _short(commit: str) -> str:
    m = re.match(r"([0-9a-f]{7,40})(.*)", commit)
    return m.group(1)[:7] + m.group(2) if m else commit


def provenance(fname: str, data: dict, rows: list[dict]) -> str:
    """One line: the file, and every commit its rows (or the file) record with the dates they ran on."""
    top_commit = data.get("commit") or ""
    top_date = data.get("date") or data.get("when") or ""
    seen: dict[str, set[str]] = {}
    for row in rows or [{}]:
        commit = str(row.get("commit") or top_commit)
        date = str(row.get("date") or top_date)[:10]
        if not commit and not date:
            continue
        seen.setdefault(commit, set())
        if date:
            seen[commit].add(date)
    parts = []
    for commit, dates in seen.items():
        if dates:
            when = " – ".join(sorted({min(dates), max(dates)}))
        else:
            when = _commit_date(commit)
            when = f"commit of {when}" if when else "date not recorded"
        parts.append(f"`{_short(commit)}` ({when})" if commit else f"commit not recorded ({when})")
    src = f"`benchmarks/results/{fname}`"
    if not parts:
        return f"*From {src}; the file records no commit or date.*"
    return f"*From {src}; commit {', '.join(parts)}.*"


# ---- number formats --------------------------------------------------------------------------------------


def f3(x) -> str:
    return "—" if x is None else f"{x:.3f}"


def f2(x) -> str:
    return "—" if x is None else f"{x:.2f}"


def sci(x, digits: int = 1) -> str:
    """``1.5e8``, ``2.0e-14``: no plus sign, no leading zero in the exponent."""
    if x is None:
        return "—"
    mant, _, exp = f"{x:.{digits}e}".partition("e")
    return f"{mant}e{int(exp)}"


def grp(x: float) -> str:
    return f"{x:,.0f}"


def rng(values, fmt=f3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "—"
    lo, hi = fmt(min(values)), fmt(max(values))
    return lo if lo == hi else f"{lo}–{hi}"


def warn(row: dict) -> str:
    return " ⚠" if row.get("overloaded") else ""


def load(row: dict) -> str:
    la = row.get("loadavg") or []
    return f"{la[0]:.1f}{warn(row)}" if la else "—"


# ---- the tables ------------------------------------------------------------------------------------------


@table("regulation.json#hours")
def _regulation_hours(d):
    sim = [r for r in d["rows"] if r["host"] == "simulator" and r["n"] == 1000]
    hours = sorted({r["hour"] for r in sim})
    by = {(r["hour"], r["method"]): r for r in sim}
    head = ["PJM hour", "tclfleet", "(a) α load following", "(b) set-point broadcast",
            "tclfleet comfort (TCL-min beyond)", "worst excursion °C", "switchings × free", "lock-out violations"]
    body = []
    for h in hours:
        t = by[(h, "tclfleet")]
        body.append([h.removeprefix("pjm:"), f3(t["composite"]), f3(by[(h, "alpha")]["composite"]),
                     f3(by[(h, "setpoint")]["composite"]), f"{t['comfort_violation_tcl_min']:.1f}",
                     f2(t["comfort_worst_excursion_C"]), f2(t["switch_ratio"]), str(t["lockout_violations"])])
    s = d["summary"]
    body.append(["**all hours: min / mean**", f"{f3(s['tclfleet']['composite_min'])} / "
                 f"{f3(s['tclfleet']['composite_mean'])}", f"{f3(s['alpha']['composite_min'])} / "
                 f"{f3(s['alpha']['composite_mean'])}", f"{f3(s['setpoint']['composite_min'])} / "
                 f"{f3(s['setpoint']['composite_mean'])}", "", "", "", ""])
    return head, body, sim


@table("regulation.json#scale")
def _regulation_scale(d):
    big = [r for r in d["rows"] if r["host"] == "simulator" and r["n"] != 1000]
    x = d["n10000"]
    head = ["N", "PJM hour", "composite", "TCL-min beyond", "switchings × free", "wall: regulate / desync"]
    body = [[grp(r["n"]), r["hour"].removeprefix("pjm:"), f3(r["composite"]),
             f"{r['comfort_violation_tcl_min']:.1f}", f2(r["switch_ratio"]),
             f"{x['wall_regulate_s']:.2f} s / {x['wall_desync_s']:.2f} s ({x['wall_ratio']:.2f}×)"] for r in big]
    return head, body, big


@table("regulation.json#afternoon")
def _regulation_afternoon(d):
    a = d.get("afternoon") or {"runs": [], "rows": []}
    head = ["afternoon", "N", "ambient", "composite per hour 16:00 … 23:00", "worst hour", "baseline error, % of base (max)",
            "TCL-min beyond", "lock-out breaks", "switchings × free", "saturated hours", "wall"]
    body = []
    for run in a["runs"]:
        hrs = [r for r in a["rows"] if r["hour"].startswith(f"pjm:{run['day']}:") and r["ambient"] == run["ambient"]
               and r["n"] == run["n"]]
        wall = f"{run['wall_s']:.1f} s" + (f" ({run['wall_ratio']:.2f}× desync)" if "wall_ratio" in run else "")
        body.append([run["day"], grp(run["n"]), run["ambient"], " ".join(f3(h["composite"]) for h in hrs),
                     f3(run["composite_min"]), f2(run["baseline_error_pct_base_max"]),
                     f"{run['comfort_violation_tcl_min']:.1f}", str(run["lockout_violations"]), f2(run["switch_ratio"]),
                     ", ".join(f"{16 + h}:00" for h in run["saturated_hours"]) or "none", wall + warn(run)])
    return head, body, a["runs"]


@table("regulation.json#afternoon_hours")
def _regulation_afternoon_hours(d):
    a = d.get("afternoon") or {"runs": [], "rows": []}
    rows = [r for r in a["rows"] if r["n"] == 1000 and r["ambient"] == "weather"]
    head = ["PJM hour", "composite", "vs estimate", "true baseline kW", "estimate kW", "error % base",
            "error % capacity", "committed kW", "offered shed / add kW", "saturated", "ambient °C"]
    body = [[r["hour"].removeprefix("pjm:"), f3(r["composite"]), f3(r["composite_vs_estimate"]),
             f"{r['baseline_true_kW']:.0f}", f"{r['baseline_est_kW']:.0f}", f"{r['baseline_error_pct_base']:+.2f}",
             f"{r['baseline_error_pct_capacity']:+.1f}", f"{r['capacity_kW']:.1f}",
             f"{r['offer_down_kW']:.0f} / {r['offer_up_kW']:.0f}", "yes" if r["saturated"] else "no",
             f"{r['ambient_mean_C']:.2f}"] for r in rows]
    return head, body, rows


@table("regulation.json#fleet")
def _regulation_fleet(d):
    rows = [r for r in d["rows"] if r["host"] == "fleet"]
    head = ["live fleet", "PJM hour", "composite", "accuracy", "delay", "precision", "capacity",
            "baseline estimate off, % of base", "worst excursion °C", "checkers", "load avg at start"]

    def who(r):   # rows from bench_scenarios.py name their scenario and run
        at = f" ({r['scenario']}, run {r['run']}{', ' + str(r['hosts']) + ' hosts' if r.get('hosts', 1) > 1 else ''}" \
             f"{', weather' if r.get('weather') else ''})" if "scenario" in r else ""
        return f"{r['n']:,} agents{at}; {r['nemesis']}"
    body = [[who(r), r["hour"].removeprefix("pjm:"), f3(r["composite"]),
             f2(r["accuracy"]), f2(r["delay"]), f2(r["precision"]), f"{r['capacity_kW']:.1f} kW",
             f2(r["baseline_err_pct_base"]) if r.get("baseline_err_pct_base") is not None else "— (known)",
             f2(r["comfort_worst_excursion_C"]) if r.get("comfort_worst_excursion_C") is not None else "—",
             "all pass" if r["all_checkers_passed"] else "fail", load(r)] for r in rows]
    return head, body, rows


@table("dnn.json#accuracy")
def _dnn_accuracy(d):
    p4, acc = d["paper_table4"], d["accuracy"]
    head = [f"α model ({d['dataset_rows']:,} held-out rows)", "RMSE (scaled α)", "MSE", "MAE",
            "P_norm error mean / max"]
    body = [["paper, Table IV", f"{p4['rmse_pct']:.2f} %", f"{p4['mse_pct']:.2f} %", f"{sci(p4['mae_rad'])} rad",
             "–"]]
    for key, label in (("paper", "paper's 2-4 network, trained here"), ("mlp", "tclfleet MLP")):
        a, p = acc[key]["alpha"], acc[key]["p_norm_check"]
        body.append([label, f"{a['rmse_pct']:.2f} %", f"{a['mse_pct']:.2g} %", f"{sci(a['mae_rad'])} rad",
                     f"{p['p_norm_mae_pp']:.2f} / {p['p_norm_max_abs_pp']:.2f} pp"])
    exact = acc["mlp"]["p_norm_check"]["exact_p_norm_max_abs_pp"]
    body.append(["exact inverse", "–", "–", "–", f"≤ {sci(exact, 0)} pp"])
    return head, body, []


@table("dnn.json#latency")
def _dnn_latency(d):
    head = ["N", "exact inverse, cold", "exact inverse, warm", "paper's network", "tclfleet MLP"]
    body = [[grp(r["n"]), f"{r['exact_cold_s'] * 1e3:.1f} ms", f"{r['exact_warm_s'] * 1e3:.1f} ms",
             f"{r['paper_s'] * 1e3:.2f} ms", f"{r['mlp_s'] * 1e3:.2f} ms"] for r in d["latency"]]
    return head, body, []


@table("dashboard.json#rows")
def _dashboard(d):
    rows = d["rows"]
    head = [""] + [f"{r['agents']:,} agents" for r in rows]
    spec = [("feeding the board, per record", lambda r: f"{r['feed_us_per_record']:.1f} µs"),
            ("one frame (server), median / p99", lambda r: f"{r['tick_ms_p50']:.1f} / {r['tick_ms_p99']:.1f} ms"),
            ("one pushed message", lambda r: f"{r['message_bytes']:,} B"),
            ("page: draw, median / p99", lambda r: f"{r['draw_ms_p50']:.1f} / {r['draw_ms_p99']:.1f} ms"),
            ("page: messages taken per message sent", lambda r: f"{r['messages_taken_per_sent']:.1f}")]
    body = [[label] + [fn(r) for r in rows] for label, fn in spec]
    return head, body, [{}]


@table("byzantine.json#rows")
def _byzantine(d):
    groups: dict[tuple, list[dict]] = {}
    for r in d["rows"]:
        groups.setdefault((r["scenario"], r["variant"], r.get("series", "")), []).append(r)
    head = ["scenario", "defences", "series", "runs", "composite", "honest f error", "P_agg excursion (capacities)",
            "dead kept present", "verdict"]
    body = []
    for (scen, variant, series), rs in groups.items():
        judged = rs[0].get("membership_judged")
        dead = rng([r.get("dead_kept_present") for r in rs], str)
        body.append([f"`{scen}` (n = {rs[0]['n']})", "on" if variant == "defended" else "off",
                     series or "—", str(len(rs)), rng([r.get("composite") for r in rs]),
                     rng([100 * r["honest_consensus_max_rel_err"] for r in rs], lambda x: f"{x:.2f} %"),
                     rng([r.get("max_excursion_cap") for r in rs], f2),
                     f"{dead} of {judged} judged", f"{sum(r['passed'] for r in rs)} of {len(rs)} pass"])
    return head, body, d["rows"]


@table("scenarios.json#runs")
def _scenarios(d):
    groups: dict[str, list[dict]] = {}
    for r in d["rows"]:
        groups.setdefault(r["scenario"], []).append(r)
    head = ["scenario", "agents", "runs", "passed", "composite", "final consensus error", "wall s", "source"]
    body = []
    for scen, rs in groups.items():
        n = rs[0].get("n")
        body.append([f"`{scen}`", grp(n) if n else "—", str(len(rs)), f"{sum(r['passed'] for r in rs)} of {len(rs)}",
                     rng([r.get("regulation_composite") for r in rs]),
                     rng([r.get("final_consensus_error") for r in rs], sci),
                     rng([r.get("wall_s") for r in rs], lambda x: f"{x:.0f}"),
                     "; ".join(sorted({r.get("source", "bench_scenarios.py") for r in rs}))])
    return head, body, d["rows"]


@table("fleet.json#rows")
def _fleet(d):
    head = ["N, hosting", "spawn", "memory per agent", "CPU per agent", "gossip deliveries/s", "to ε = 1e-6",
            "checkers", "load at start"]
    def conv(r):   # a regulating fleet under weather follows a moving mean: no convergence time
        return "—" if r.get("converge_s") is None else f"{r['converge_s']:.1f} s"

    def final(r):
        return "" if r.get("final_consensus_error") is None else f" (final {sci(r['final_consensus_error'])})"
    body = [[f"{r['n']:,}, {r['hosting']}" + (f" ({r['hosts']} emulated hosts)" if r.get("hosts", 1) > 1 else "")
             + (f", {r['transport']} transport" if r.get("transport") else "")
             + (f", {r['workload']}" if r.get("workload") else ""),
             f"{r['spawn_s']:.1f} s", f"{r['private_MiB_per_agent']:.2f} MiB private",
             f"{100 * r['cpu_s_per_agent_per_s']:.3f} % of a core",
             f"{r['deliveries_per_s']:,.0f} (gossip {r['gossip_period_s']:g} s)", conv(r),
             ("pass" if r["passed"] else "fail") + final(r), load(r)]
            for r in d["rows"]]
    return head, body, d["rows"]


@table("bringup.json#rows")
def _bringup(d):
    head = ["N, hosting", "build", "up (spawn)", "router CPU", "workers' CPU", "harness CPU", "load at start", "note"]
    body = [[f"{r['n']:,}, {r['hosting']}", f"`{r['commit']}`", f"{r['spawn_s']:.1f} s",
             f"{r['cpu_s_at_up']['router']:.1f} s", f"{r['cpu_s_at_up']['worker']:.1f} s",
             f"{r['harness_cpu_s']:.1f} s", load(r), r.get("note", "—")] for r in d["rows"]]
    return head, body, d["rows"]


@table("simulator.json#rows")
def _simulator(d):
    by = {(r["law"], r["n"], r["control_step_s"]): r for r in d["rows"]}
    head = ["law, N", "h = 10 s: events", "× stepped", "numpy events (no numba)", "h = 60 s: events", "× stepped",
            "identical samples", "load avg at start, h = 10 / 60 s"]
    body = []
    for law, n in sorted({(r["law"], r["n"]) for r in d["rows"]}):
        a, b = by[(law, n, 10.0)], by[(law, n, 60.0)]
        body.append([f"{'DA' if law == 'da' else law}, {n:,}", f"{sci(a['events_tcl_steps_per_s'])}{warn(a)}",
                     f"{a['speedup_vs_stepped']:.1f}×", sci(a['events_numpy_tcl_steps_per_s']),
                     f"{sci(b['events_tcl_steps_per_s'])}{warn(b)}", f"{b['speedup_vs_stepped']:.1f}×",
                     f"{min(a['samples_identical_frac'], b['samples_identical_frac']):.4f}",
                     f"{a['loadavg'][0]:.2f} / {b['loadavg'][0]:.2f}"])
    body.append(["naive per-agent Python loop", sci(d['naive_python_tcl_steps_per_s']), "", "", "", "", "", ""])
    return head, body, d["rows"] + [d["naive_python"]]


@table("peers.json#rows")
def _peers(d):
    by = {(r["n"], r["tool"]): r for r in d["rows"]}
    # tclfleet at its other ticks (bench_peers --ticks): rows tclfleet@<t>s
    others = sorted({r["tool"] for r in d["rows"] if r["tool"].startswith("tclfleet@")}, key=lambda k: -float(k[9:-1]))
    head = ["N, hours", "GridLAB-D", "numpy loop", "tclfleet simulate --no-plots", "with plots",
            *[x for k in others for x in (f"at a {k[9:-1]}-s tick", "numpy / it")],
            "GridLAB-D / tclfleet", "numpy / tclfleet", "mean duty GLD / numpy / tclfleet", "load avg at start"]
    body = []
    for n in sorted({r["n"] for r in d["rows"]}):
        g, np_, t, tp = (by[(n, k)] for k in ("gridlabd", "numpy", "tclfleet", "tclfleet+plots"))
        at = []
        for k in others:
            o = by.get((n, k))
            at += ["—", "—"] if o is None else [
                f"{o['wall_s']:.2f} s ({o['cpu_s']:.2f}){warn(o)}",
                f"{np_['wall_s'] / o['wall_s']:.2f}× ({np_['cpu_s'] / o['cpu_s']:.2f}×)"]

        def wall(r):
            return f"{r['wall_s']:.2f} s ({r['cpu_s']:.2f}){warn(r)}"

        def ratio(r):
            return f"{r['wall_ratio_vs_tclfleet']:.{0 if r['wall_ratio_vs_tclfleet'] > 100 else 2}f}× " \
                   f"({r['cpu_ratio_vs_tclfleet']:.{0 if r['cpu_ratio_vs_tclfleet'] > 100 else 2}f}×)"
        body.append([f"{n:,}, {t['hours']:g} h", wall(g), wall(np_), f"{wall(t)} (tick {t.get('tick_s', 100.0):g} s)",
                     wall(tp), *at, ratio(g), ratio(np_),
                     f"{g['mean_duty']:.4f} / {np_['mean_duty']:.4f} / {t['mean_duty']:.4f}",
                     ", ".join(f"{r['loadavg'][0]:.2f}" for r in (g, np_, t))])
    return head, body, d["rows"]


@table("schema.json#rows")
def _schema(d):
    head = ["frames", f"hand-written validators ({d['before']}), per s", "msgspec declarations, per s", "ratio"]
    body = [[f"`{r['mix']}`", f"{r['before_per_s']:,}", f"{r['after_per_s']:,}", f"{r['ratio']:.2f}×"]
            for r in d["rows"]]
    return head, body, [{}]


@table("hosts.json#rows")
def _hosts(d):
    head = ["transport", "agents", "loss into one host", "gossip lag p99 before / during (median of agents)",
            "accepted per agent per s, before / during", "packets nft dropped", "consensus"]
    body = [[r["transport"], str(r["n"]), f"{r['percent']:g} %",
             f"{r['before']['lag_p99_ms_median']:g} / {r['during']['lag_p99_ms_median']:g} ms",
             f"{r['before']['accepted_per_agent_per_s']:.1f} / {r['during']['accepted_per_agent_per_s']:.1f}",
             f"{r['nft_dropped_packets']:,}", r["consensus"]] for r in d["rows"]]
    return head, body, [{}]


@table("flood.json#summary")
def _flood(d):
    w, c = d["worker"], d["coordinator"]
    head = ["flooded", "junk frames", "rate", "RSS growth", "shed", "kept working", "every frame accounted"]
    body = [["agents' worker (6 agents)", f"{w['frames']:,}", f"{w['flood_rate_hz']:,.0f}/s",
             f"{w['rss_growth_mib']:.2f} MiB", f"{w['worker']['overload']:,}",
             f"consensus ε = {w['eps']:g} in {w['time_to_eps_s']:.2f} s during the flood", str(w["accounted"])],
            ["coordinator", f"{c['frames']:,}", f"{c['flood_rate_hz']:,.0f}/s", f"{c['rss_growth_mib']:.2f} MiB",
             f"{sum(c['inbox']['shed'].values()):,}",
             f"{c['commands_during_flood']} commands re-signed during the flood", str(c["accounted"])]]
    return head, body, [{}]


@table("firmware.json#summary")
def _firmware(d):
    m, st = d["memory"], d["standalone_tick_cycles"]
    golden = sum(v["samples"] for v in d["golden_avr"].values())
    bad = sum(v["mismatches"] for v in d["golden_avr"].values())
    head = ["ATmega328P (simavr)", "value"]
    body = [["flash", f"{m['flash_bytes']:,} B ({100 * m['flash_frac']:.0f} %)"],
            ["SRAM, static / peak", f"{m['sram_static_bytes']} B / {d['sram_peak_bytes']} B "
                                    f"({100 * m['sram_static_frac']:.0f} % / {100 * d['sram_peak_frac']:.0f} %)"],
            ["control tick, 4 agents, median", f"{st['median']:,} cycles of {st['tick_period_cycles']:,} "
                                               f"(CPU at most {100 * st['cpu_load_max']:.1f} %)"],
            ["golden vectors on the AVR", f"{bad} mismatched samples of {golden:,}"],
            ["emulator speed", f"{d['emulator']['speed_x']:.1f}× real time"]]
    return head, body, [{}]


def _rounds(measured, predicted) -> str:
    return f"{'—' if measured is None else f'{measured:.0f}'} ({'—' if predicted is None else f'{predicted:.0f}'})"


@table("agents.json#runs")
def _agents(d):
    head = ["agents, sessions", "gossip deliveries/s (raw zenoh)", "agents / raw", "lag median / p99",
            "RSS per agent", "rounds to ε (predicted)"]
    body = [[f"{r['n']:,}, {r['sessions'].replace('_', ' ')}",
             f"{r['agents']['delivered_gossip_per_s']:,.0f} ({r['raw']['deliveries_per_s']:,.0f})",
             f"{r['agents_vs_raw']:.2f}", f"{r['agents']['lag_median_ms']:.0f} / {r['agents']['lag_p99_ms']:.0f} ms",
             f"{r['agents']['rss_per_agent_mb']:.2f} MB",
             _rounds(r['agents'].get('rounds_to_eps'), r['prediction'].get('predicted_rounds_to_eps'))]
            for r in d["runs"]]
    return head, body, [{}]


@table("zenoh_routes.json#rows")
def _zenoh_routes(d):
    head = ["gossip subscribers", "key", "put as", "router µs per put", "sessions' µs per put"]
    body = [[f"{r['subscribers']:,}", r["leaf"].replace("_", " "), r["mode"], f"{r['router_us_per_put']:,.1f}",
             f"{r['sessions_us_per_put']:,.1f}{warn(r)}"] for r in d["rows"]]
    return head, body, d["rows"]


# ---- rendering -------------------------------------------------------------------------------------------


def _cell(value) -> str:
    """A table cell: pipes escaped, and ``<`` outside code spans too (``agent/<id>`` is not an HTML tag)."""
    parts = str(value).replace("|", r"\|").split("`")
    return "`".join(p if i % 2 else p.replace("<", "&lt;") for i, p in enumerate(parts))


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def render_table(name: str, results: Path = RESULTS) -> str:
    fname, _, key = name.partition("#")
    if name not in TABLES:
        raise KeyError(f"unknown figure table {name!r} (known: {', '.join(sorted(TABLES))})")
    data = json.loads((results / fname).read_text())
    head, body, rows = TABLES[name](data)
    lines = [_row(head), "|" + "---|" * len(head), *(_row(r) for r in body), "", provenance(fname, data, rows)]
    return "\n".join(lines) + "\n"


def render(text: str, results: Path = RESULTS) -> str:
    return _BLOCK.sub(lambda m: m.group(1) + render_table(m.group("name"), results) + m.group(4), text)


def blocks(text: str) -> list[str]:
    return [m.group("name") for m in _BLOCK.finditer(text)]


def stale(root: Path = ROOT) -> list[str]:
    """The doc files whose figure blocks differ from what the result files give."""
    return [str(p.relative_to(root)) for p in doc_files(root)
            if p.exists() and render(p.read_text(), root / "benchmarks" / "results") != p.read_text()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python docs/gen_tables.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only report stale blocks (exit 1 if any)")
    ap.add_argument("--list", action="store_true", help="list the tables it can render")
    args = ap.parse_args(argv)
    if args.list:
        print("\n".join(sorted(TABLES)))
        return 0
    try:
        bad = stale()
    except (KeyError, OSError, ValueError) as e:
        print(f"gen_tables: {e}", file=sys.stderr)
        return 2
    return refresh(bad, render, ROOT, args.check, "figure tables", "python docs/gen_tables.py")


if __name__ == "__main__":
    sys.exit(main())
