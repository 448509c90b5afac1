"""The fleet-run report: a Markdown page with the verdict table, every checker's plot and what the
history recorded (the store's run summary, :func:`coordinator.report.summary_lines`; ``tclfleet
report RUN_FOLDER`` renders the recorded run itself), and beside it ``report.html``, the same page
self-contained (:mod:`tclfleet.fleet.htmlreport`: plots embedded, no external reference).

A ``dashboard.png`` in the run folder (a screenshot of the live dashboard, e.g. saved by its
browser test) gets its own "Dashboard" section in both."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from coordinator.report import summary_lines
from coordinator.store import TelemetryStore
from coordinator.store_schema import StoreError
from tclbase.runfolder import write_json

from .history import HISTORY_FILE
from .scenario import FleetScenario
from .verdict import Verdict

DASHBOARD_PNG = "dashboard.png"


def write_report(folder: Path, sc: FleetScenario, verdicts: list[Verdict], info: dict[str, Any],
                 progress: bool = True) -> Path:
    """Write ``report.md``, ``report.html`` and ``verdicts.json`` into ``folder``; returns report.md's path.
    ``progress``: a bar on stderr (terminal only) over the page and each embedded image."""
    from tclfleet.progress import bar

    from .htmlreport import markdown_to_html

    ok = all(v.passed for v in verdicts)
    lines = [f"# Fleet run `{sc.name}` — {'PASS' if ok else 'FAIL'}", "",
             f"{sc.description}" if sc.description else "", "",
             f"- agents: {sc.n} ({sc.hosting} hosting, {sc.agents_per_worker if sc.hosting != 'processes' else 1} per "
             f"process), topology {sc.topology}, consensus {sc.algorithm}, speed-up {sc.speedup:g}×",
             f"- duration {sc.duration_s:g} s after the fleet was up (spawn took {info.get('spawn_s', 0):.1f} s)",
             "- phases: " + ", ".join(f"{p.mode} from {p.t_s:g} s" for p in sc.phases),
             "- nemesis: " + (", ".join(f"{f.fault} at {f.t_s:g} s" for f in sc.nemesis) or "none"), "",
             "| checker | verdict | summary |", "|---|---|---|"]
    for v in verdicts:
        lines.append(f"| {v.name} | {'pass' if v.passed else '**FAIL**'} | {v.summary} |")
    lines.append("")
    if (folder / DASHBOARD_PNG).is_file():
        lines += ["## Dashboard", "", f"![dashboard]({DASHBOARD_PNG})", ""]
    for v in verdicts:
        if v.plot:
            lines += [f"## {v.name}", "", f"![{v.name}]({v.plot})", ""]
    if info.get("nemesis_errors"):
        lines += ["## Nemesis errors", ""] + [f"- {e}" for e in info["nemesis_errors"]] + [""]
    try:
        with TelemetryStore(folder / HISTORY_FILE, readonly=True) as st:
            lines += ["## Recorded history", "", *summary_lines(st, st.run())]
    except StoreError as e:
        lines += ["## Recorded history", "", f"unreadable: {e}"]
    md = "\n".join(lines) + "\n"
    images = sum(1 for v in verdicts if v.plot) + (folder / DASHBOARD_PNG).is_file()
    pb = bar(2 + images, "report", unit="step", enabled=progress, leave=False)
    try:
        path = folder / "report.md"
        path.write_text(md)
        pb.update(1)
        page = markdown_to_html(md, folder, on_image=lambda _src: pb.update(1))
        (folder / "report.html").write_text(page, encoding="utf-8")
        pb.update(1)
    finally:
        pb.close()
    write_json(folder / "verdicts.json", {"passed": ok, "verdicts": [v.as_json() for v in verdicts]})
    return path
