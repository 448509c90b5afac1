"""Scenario validation (exit code 2 naming the field), the simulate CLI and its run folder."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tclfleet.cli import main
from tclfleet.sim.scenario import ScenarioError, parse_scenario

BASE = """
name = "t"
seed = 1
[fleet]
n = 50
P = 1.66
Ts = 27.0
delta = 3.0
Ta = 32.0
f = [0.0029, 0.0033]
d = [0.422, 0.482]
[control]
W = 1e-5
[time]
duration = 3600
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "sc.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("patch, field", [
    (("n = 50", "n = 0"), "fleet.n"),
    (("n = 50", "n = 2.5"), "fleet.n"),
    (("P = 1.66", "P = -1.0"), "fleet.P"),
    (("P = 1.66", "P = nan"), "fleet.P"),
    (("P = 1.66", "P = inf"), "fleet.P"),
    (("d = [0.422, 0.482]", "d = [0.422, 1.2]"), "fleet.d[1]"),   # the range's end that is out
    (("d = [0.422, 0.482]", "d = [0.482, 0.422]"), "fleet.d"),
    (("f = [0.0029, 0.0033]", "f = [0.0033, 0.0029]"), "fleet.f"),
    (("f = [0.0029, 0.0033]", 'f = "fast"'), "fleet.f"),
    (("Ta = 32.0", "Ta = 28.0"), "fleet.Ta"),
    (("W = 1e-5", "W = -1"), "control.W"),
    (("W = 1e-5", "W = 1e-5\nbogus = 3"), "control.bogus"),
    (("seed = 1", "seed = 1\nextra = 2"), "extra"),
    (("duration = 3600", "duration = 0"), "time.duration"),
    (("duration = 3600", "duration = 3600\ncontrol_step = 7.5"), "time.control_step"),
    (("W = 1e-5", "W = 1e-5\nalpha = \"2pi/Q\""), "control.alpha"),
    (("W = 1e-5", "W = 1e-5\ntopology = \"star\""), "control.topology"),
    (("W = 1e-5", "W = 1e-5\nguard = 1"), "control.guard"),
])
def test_bad_scenarios_exit_2_naming_the_field(tmp_path, capsys, patch, field):
    old, new = patch
    assert old in BASE
    path = write(tmp_path, BASE.replace(old, new, 1))
    out = tmp_path / "run"
    rc = main(["simulate", str(path), "-o", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"'{field}'" in err
    assert not out.exists()
    assert not list(tmp_path.glob(".run.tmp-*"))


def test_r_and_c_alternative_derives_f_and_d():
    import tomllib

    raw = tomllib.loads(BASE.replace("f = [0.0029, 0.0033]\nd = [0.422, 0.482]", "R = 2.0\nC = 10.0")
                        .replace("Ts = 27.0", "Ts = 20.0").replace("delta = 3.0", "delta = 1.0")
                        .replace("P = 1.66", "P = 14.0"))
    sc = parse_scenario(raw)
    assert "R" in sc.params and "f" not in sc.params
    with pytest.raises(ScenarioError) as e:
        parse_scenario({**raw, "fleet": {**raw["fleet"], "f": 0.003}})
    assert e.value.field == "fleet.R"


def test_simulate_writes_a_complete_run_folder(tmp_path):
    path = write(tmp_path, BASE)
    out = tmp_path / "run"
    assert main(["simulate", str(path), "-o", str(out), "--no-progress"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"metrics.json", "power.csv", "frequency.csv", "tcl_sample.csv", "power.png", "temperatures.png",
            "frequency.png", "scenario.toml"} <= names
    m = json.loads((out / "metrics.json").read_text())
    assert m["n"] == 50 and m["law"] == "da"
    rows = (out / "power.csv").read_text().splitlines()
    assert rows[0] == "t_s,p_agg_kW,alpha_rad" and len(rows) == 3601
    # the copied scenario reproduces the run exactly
    out2 = tmp_path / "run2"
    assert main(["simulate", str(out / "scenario.toml"), "-o", str(out2), "--no-progress"]) == 0
    assert (out2 / "power.csv").read_text() == (out / "power.csv").read_text()
    # refuses to clobber without --overwrite
    assert main(["simulate", str(path), "-o", str(out), "--no-progress"]) == 2


def test_simulate_no_plots_needs_no_plotting_library(tmp_path, monkeypatch, capsys):
    """``--no-plots`` writes the data without matplotlib; without it, a missing matplotlib is exit 2
    naming the extra (issue 27: the command demanded [plots] either way)."""
    import tclbase.errors

    real = tclbase.errors.missing_modules
    monkeypatch.setattr(tclbase.errors, "missing_modules", lambda mods: [m for m in mods if m == "matplotlib"]
                        + real([m for m in mods if m != "matplotlib"]))
    monkeypatch.setitem(sys.modules, "matplotlib", None)       # an import of it would fail
    path = write(tmp_path, BASE)
    assert main(["simulate", str(path), "-o", str(tmp_path / "data"), "--no-plots", "--no-progress"]) == 0
    names = {p.name for p in (tmp_path / "data").iterdir()}
    assert {"metrics.json", "power.csv"} <= names and not any(n.endswith(".png") for n in names)
    assert main(["simulate", str(path), "-o", str(tmp_path / "plots"), "--no-progress"]) == 2
    assert "plots" in capsys.readouterr().err and not (tmp_path / "plots").exists()


def test_cli_help_and_misuse():
    exe = [sys.executable, "-m", "tclfleet.cli"]
    r = subprocess.run(exe + ["--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "simulate" in r.stdout and "reproduce" in r.stdout
    r = subprocess.run(exe + ["simulate", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "scenario" in r.stdout
    r = subprocess.run(exe + ["simulate"], capture_output=True, text=True)
    assert r.returncode == 2
    r = subprocess.run(exe + ["simulate", "/nonexistent.toml"], capture_output=True, text=True)
    assert r.returncode == 2 and "cannot read" in r.stderr
    r = subprocess.run(exe + ["reproduce", "--only", "nope"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown experiment" in r.stderr
