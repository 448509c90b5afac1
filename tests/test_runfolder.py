"""Run folders: ``--overwrite`` replaces only a folder this tool wrote (its ``.tclfleet-run`` marker);
anything else, and odd paths (``-o .``, under a file, in /proc or /sys), is one line naming the path,
exit 2, and a failed run leaves nothing behind (no ``.NAME.tmp-*``, no ``.NAME.old-PID``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tclbase.runfolder import MARKER, RunFolderError, atomic_dir, check_run_folder
from tclfleet.cli import main

ROOT = Path(__file__).resolve().parents[1]
SC = """
name = "t"
seed = 1
[fleet]
n = 10
P = 1.66
Ts = 27.0
delta = 3.0
Ta = 32.0
f = [0.0029, 0.0033]
d = [0.422, 0.482]
[control]
W = 1e-5
[time]
duration = 600
"""


@pytest.fixture
def scenario(tmp_path) -> Path:
    p = tmp_path / "sc.toml"
    p.write_text(SC)
    return p


def simulate(scenario: Path, out: str | Path, *extra: str) -> int:
    return main(["simulate", str(scenario), "-o", str(out), "--no-progress", "--no-plots", *extra])


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def test_a_run_folder_has_the_marker_and_overwrite_replaces_it(tmp_path, scenario):
    out = tmp_path / "run"
    assert simulate(scenario, out) == 0
    assert (out / MARKER).is_file()
    (out / "stale.txt").write_text("from the first run")
    assert simulate(scenario, out, "--overwrite") == 0
    assert (out / MARKER).is_file() and (out / "metrics.json").is_file() and not (out / "stale.txt").exists()
    assert leftovers(tmp_path) == []


def test_overwrite_refuses_a_folder_this_tool_did_not_write(tmp_path, scenario, capsys):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "thesis.tex").write_text(r"\documentclass{article}")
    assert simulate(scenario, out, "--overwrite") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(out) in err and MARKER in err, err
    assert (out / "thesis.tex").read_text() == r"\documentclass{article}"
    assert leftovers(tmp_path) == []


def test_overwrite_refuses_a_plain_file_and_leaves_no_old_copy(tmp_path, scenario, capsys):
    out = tmp_path / "notes.txt"
    out.write_text("keep me")
    assert simulate(scenario, out, "--overwrite") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(out) in err and "is a file" in err, err
    assert out.read_text() == "keep me"
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("where", [".", "..", "file/sub", "/proc/tclfleet-run", "/sys/tclfleet-run", "/"])
def test_odd_output_paths_are_one_line_exit_2_and_leave_nothing(tmp_path, scenario, where, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    (work / "file").write_text("a regular file")
    monkeypatch.chdir(work)
    before = sorted(p.name for p in work.iterdir())
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "simulate", str(scenario), "-o", where,
                        "--overwrite", "--no-progress", "--no-plots"], capture_output=True, text=True, timeout=120,
                       cwd=work)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert where in r.stderr, r.stderr
    assert sorted(p.name for p in work.iterdir()) == before
    assert leftovers(work) == [] and leftovers(tmp_path) == []


def test_atomic_dir_refuses_unmarked_folders_and_cleans_up_on_failure(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    with pytest.raises(RunFolderError, match="not a run folder written by tclfleet"):
        with atomic_dir(mine, overwrite=True):
            pass
    with pytest.raises(RuntimeError):
        with atomic_dir(tmp_path / "new") as tmp:
            (tmp / "x").write_text("half")
            raise RuntimeError("the run failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]
    with atomic_dir(tmp_path / "new") as tmp:
        (tmp / "x").write_text("whole")
    check_run_folder(tmp_path / "new", overwrite=True)   # marked: may be replaced
    with pytest.raises(RunFolderError, match="exists"):
        check_run_folder(tmp_path / "new", overwrite=False)


@pytest.mark.parametrize("argv", [
    ["regulate", "{sc}", "--method", "tclfleet"],
    ["loadfollow", "{sc}"],
    ["reproduce", "--only", "case1", "--quick"],
    ["fleet", "run", str(ROOT / "tclfleet" / "scenarios" / "fleet_demo.toml")],
])
def test_every_overwrite_command_refuses_a_foreign_folder_before_running(tmp_path, scenario, argv, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "data.csv").write_text("1,2\n")
    args = [a.replace("{sc}", str(scenario)) for a in argv] + ["-o", str(out)]
    if argv[0] != "reproduce":        # reproduce always replaces its report folder
        args.append("--overwrite")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(out) in err and MARKER in err, err
    assert sorted(p.name for p in out.iterdir()) == ["data.csv"]
