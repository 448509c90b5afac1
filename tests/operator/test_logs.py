"""tclfleet.logs and the CLI's -v/--log-level: JSON lines that parse, levels that hold, misuse exits 2."""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import pytest

from tclfleet import logs
from tclfleet.cli import _leaves, build_parser, main


@pytest.fixture(autouse=True)
def _restore_logging():
    root = logging.getLogger()
    before, level = list(root.handlers), root.level
    yield
    logs.setup(logging.WARNING)
    for h in list(root.handlers):
        if h not in before:
            root.removeHandler(h)
            h.close()
    root.setLevel(level)


def test_setup_writes_structured_json_lines_and_keeps_stderr_at_its_level(tmp_path, capsys):
    path = tmp_path / "sub" / "x.jsonl"
    logs.setup("warning", path, process="tester")
    log = logging.getLogger("tclfleet.test")
    log.debug("not kept anywhere")
    log.info("joined %d agents", 3, extra={"agents": 3, "ids": ("a", "b"), "obj": object()})
    try:
        raise ZeroDivisionError("boom")
    except ZeroDivisionError:
        log.exception("it failed")
    recs = [json.loads(x) for x in path.read_text().splitlines()]
    assert [r["message"] for r in recs] == ["joined 3 agents", "it failed"]   # the file keeps INFO
    info, err = recs
    assert info["level"] == "INFO" and info["logger"] == "tclfleet.test" and info["process"] == "tester"
    assert info["agents"] == 3 and info["ids"] == ["a", "b"] and info["obj"].startswith("<object")
    assert isinstance(info["pid"], int) and info["ts"] > 1e9 and info["time"].endswith("Z")
    assert "ZeroDivisionError" in err["exc_info"] and err["level"] == "ERROR"
    stderr = capsys.readouterr().err
    assert "it failed" in stderr and "joined" not in stderr      # stderr at WARNING
    logs.setup(logging.DEBUG, path)                              # replaces, never duplicates, its handlers
    log.debug("now kept")
    assert sum(1 for h in logging.getLogger().handlers if getattr(h, "_tclfleet_handler", False)) == 2
    assert json.loads(path.read_text().splitlines()[-1])["message"] == "now kept"
    assert "now kept" in capsys.readouterr().err


def test_levels_from_flags_and_environment(tmp_path, monkeypatch):
    assert logs.level_from_args(0) == logging.WARNING
    assert logs.level_from_args(1) == logging.INFO
    assert logs.level_from_args(2) == logging.DEBUG == logs.level_from_args(5)
    assert logs.level_from_args(2, "error") == logging.ERROR
    with pytest.raises(ValueError, match="loud"):
        logs.parse_level("loud")
    monkeypatch.delenv(logs.ENV_NAME, raising=False)
    env = logs.child_env(tmp_path, logging.INFO)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert logs.setup_from_env("w7")
    logging.getLogger("x").info("hello from a child")
    rec = json.loads((tmp_path / "w7.jsonl").read_text())
    assert rec["process"] == "w7" and rec["message"] == "hello from a child"


def test_every_leaf_subcommand_takes_the_log_flags_and_main_applies_them(tmp_path, capsys):
    parser = build_parser()
    leaves = [p for p in _leaves(parser) if p is not parser]
    assert len(leaves) > 15
    for p in leaves:
        opts = {s for a in p._actions for s in a.option_strings}
        assert {"-v", "--verbose", "--log-level"} <= opts, p.prog
    assert main(["keys", "new", "--out", str(tmp_path / "k.key"), "-vv"]) == 0
    assert logging.getLogger().level == logging.DEBUG
    assert main(["keys", "new", "--out", str(tmp_path / "k2.key"), "-v", "--log-level", "error"]) == 0
    assert logging.getLogger().level == logging.ERROR


def test_a_bad_log_level_exits_2_naming_the_flag(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tclfleet.cli", "keys", "new", "--out", str(tmp_path / "k.key"),
                        "--log-level", "loud"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--log-level" in r.stderr and "loud" in r.stderr
    assert not (tmp_path / "k.key").exists()
