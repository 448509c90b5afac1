"""``tclfleet report`` reads both kinds of run — a coordinator's store and a fleet run folder (also
one written in the old history format) — with one renderer; the fleet report carries the same
store summary under its verdicts."""

from __future__ import annotations

import tomllib

from coordinator.store import TelemetryStore
from tclfleet.cli import main
from tclfleet.fleet.history import History
from tclfleet.fleet.report import write_report
from tclfleet.fleet.scenario import parse_fleet_scenario
from tclfleet.fleet.verdict import Verdict

from .test_store import FLEET_DDL, frame, old_file

SCENARIO = 'name = "rep"\nduration_s = 10\n[fleet]\nn = 2\n'


def coordinator_store(path):
    with TelemetryStore(path) as st:
        run = st.begin_run("coord", "coordinator", {"fleet": "f"})
        sink = st.sink(run)
        sink("membership", {"ts": 1000.0, "agent": "a1", "event": "join"})
        sink("membership", {"ts": 1000.5, "agent": "a2", "event": "join"})
        for i in range(20):
            sink("telemetry", {"ts": 1001.0 + i, "frame": frame(i, agent=f"a{1 + i % 2}")})
            sink("sample", {"ts": 1001.0 + i, "t": 10.0 * i, "p_agg": 1.66 * (i % 2), "n_live": 2, "n_reporting": 2,
                            "alpha": 3.14})
        sink("command", {"ts": 1002.0, "alpha": 3.14, "mode": "desync", "n": 2})
        st.end_run(run, {"live": 2, "counters": {"tm_accepted": 20}})


def fleet_folder(folder):
    folder.mkdir()
    h = History(folder / "history.sqlite", t0=5000.0, name="rep")
    h.meta("t0", 5000.0)
    h.meta("scenario", tomllib.loads(SCENARIO))
    h.membership("a1", "join", ts=5000.5)
    h.event("fault", None, ts=5002.0, fault="kill", t_s=2)
    for i in range(10):
        h.telemetry(frame(i, agent=f"a{i % 2}"), ts=5001.0 + i)
        h.sample(1.66, 2, 2, ts=5001.0 + i)
    h.close()


def test_report_of_a_coordinator_store_run(tmp_path):
    db = tmp_path / "t.db"
    coordinator_store(db)
    out = tmp_path / "rep"
    assert main(["report", "coord", "--store", str(db), "-o", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert md.startswith("# Run 1: coord (coordinator)")
    assert "| counters.tm_accepted | 20 |" in md and "| telemetry rows | 20 |" in md and "| commands | 1 |" in md
    assert "| membership events | 2 |" in md and "| 1000.5 | a2 | join |  |" in md
    for png in ("p_agg.png", "telemetry.png"):
        assert f"]({png})" in md and (out / png).stat().st_size > 5000
    assert "p_norm.png" not in md    # no load-following windows
    assert main(["report", "coord", "--store", str(db), "-o", str(out)]) == 2        # exists: not overwritten
    assert main(["report", "7", "--store", str(db)]) == 2


def test_report_of_a_fleet_run_folder(tmp_path, capsys):
    folder = tmp_path / "fleet_run"
    fleet_folder(folder)
    assert main(["report", "--store", str(folder)]) == 0                       # lists its run
    listing = capsys.readouterr().out.split()
    assert listing[:3] == ["1", "rep", "fleet"]
    out = tmp_path / "rep"
    assert main(["report", str(folder), "-o", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert md.startswith("# Run 1: rep (fleet)")
    assert "| telemetry rows | 10 |" in md and "| samples (P_agg) | 10 |" in md and "| other events | 1 |" in md
    assert "| 5000.5 | a1 | join |  |" in md
    assert (out / "p_agg.png").stat().st_size > 5000 and (out / "telemetry.png").stat().st_size > 5000
    # the fleet's own report puts the same summary under its verdicts
    write_report(folder, parse_fleet_scenario(tomllib.loads(SCENARIO)), [Verdict("liveness", True, "ok")], {})
    fmd = (folder / "report.md").read_text()
    assert "| liveness | pass | ok |" in fmd and "## Recorded history" in fmd and "| telemetry rows | 10 |" in fmd


def test_report_of_an_old_format_fleet_folder_leaves_it_as_it_was(tmp_path):
    folder = tmp_path / "old_run"
    folder.mkdir()
    db = old_file(folder / "history.sqlite", FLEET_DDL)
    before = db.read_bytes()
    out = tmp_path / "rep"
    assert main(["report", str(folder), "-o", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert md.startswith("# Run 1: old_fleet (fleet)") and "| telemetry rows | 2 |" in md
    assert "| dropped or shed | 4 " in md and (out / "p_agg.png").exists()
    assert db.read_bytes() == before


def test_report_misuse_exits_2(tmp_path, capsys):
    assert main(["report", "--store", str(tmp_path / "missing.db")]) == 2
    assert "no such store" in capsys.readouterr().err
    (tmp_path / "empty_folder").mkdir()
    assert main(["report", str(tmp_path / "empty_folder")]) == 2
