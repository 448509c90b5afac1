"""Logging of every ``tclfleet`` process: readable lines on stderr, structured JSON lines in a file.

:func:`setup` configures the root logger once per process: a human-readable handler on stderr at
the chosen level (``-v`` INFO, ``-vv`` DEBUG, ``--log-level``; default WARNING) and, when a path
is given, a JSON-lines handler at ``min(level, INFO)`` — a file is for reading afterwards, so it
keeps what stderr leaves out. One line per record::

    {"ts": 1766016000.123, "time": "2026-12-18T00:00:00.123Z", "level": "INFO",
     "logger": "coordinator.service", "message": "...", "process": "coordinator", "pid": 4242,
     "thread": "coordinator", "exc_info": "Traceback ...", <every extra= field>}

Child processes of a fleet run (router, coordinator, workers) are configured through the
environment (:func:`child_env`, read by :func:`setup_from_env`): ``TCLFLEET_LOG_LEVEL`` (the
stderr level), ``TCLFLEET_LOG_JSONL`` (a path with ``{name}``, the process's name filling it) and
``TCLFLEET_LOG_NAME`` (that name, when the process cannot tell it from its spec file).
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

__all__ = ["ENV_JSONL", "ENV_LEVEL", "ENV_NAME", "JsonLinesFormatter", "add_jsonl", "child_env", "current_level",
           "level_from_args", "parse_level", "setup", "setup_from_env"]

ENV_LEVEL, ENV_JSONL, ENV_NAME = "TCLFLEET_LOG_LEVEL", "TCLFLEET_LOG_JSONL", "TCLFLEET_LOG_NAME"
LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
DEFAULT = logging.WARNING

# LogRecord's own attributes: whatever else a record carries came from ``extra=``
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}
_MARK = "_tclfleet_handler"          # handlers this module installed (setup replaces only those)
_state: dict[str, Any] = {"level": DEFAULT, "name": None}


class _Stderr(logging.StreamHandler):
    """A handler on whatever ``sys.stderr`` is when a record is emitted (not when it was made):
    a test's capture or a child's redirected stderr replaced after setup still gets the lines."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):  # noqa: D102
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def parse_level(text: str) -> int:
    """A level name (case-insensitive: debug, info, warning, error, critical) as a number.

    Raises
    ------
    ValueError
        Naming the accepted names.
    """
    name = str(text).strip().upper()
    if name not in LEVELS:
        raise ValueError(f"unknown log level {text!r} (one of {', '.join(n.lower() for n in LEVELS)})")
    return getattr(logging, name)


def level_from_args(verbose: int = 0, log_level: str | None = None) -> int:
    """``--log-level`` if given, else WARNING lowered by ``-v`` (INFO) / ``-vv`` (DEBUG)."""
    if log_level is not None:
        return parse_level(log_level)
    return {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)


class JsonLinesFormatter(logging.Formatter):
    """One JSON object per record (see the module docstring); values JSON cannot hold become ``repr``."""

    def __init__(self, process: str | None = None) -> None:
        super().__init__()
        self.process = process

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "time": _dt.datetime.fromtimestamp(record.created, _dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z",
            "level": record.levelname, "logger": record.name, "message": record.getMessage(),
            "process": self.process or record.processName, "pid": record.process, "thread": record.threadName,
        }
        if record.exc_info:
            out["exc_info"] = self.formatException(record.exc_info)
        if record.stack_info:
            out["stack_info"] = record.stack_info
        for k, v in vars(record).items():
            if k not in _STANDARD and k not in out and not k.startswith("_"):
                out[k] = v
        return json.dumps(out, default=repr, ensure_ascii=False)


def _file_level(level: int) -> int:
    return min(level, logging.INFO)


def add_jsonl(path: str | Path, level: int | None = None, process: str | None = None) -> logging.Handler:
    """Add a JSON-lines handler writing ``path`` (created with its folder) to the root logger, at
    ``level`` (default ``min(current level, INFO)``); returns it (remove it with
    ``logging.getLogger().removeHandler(h); h.close()``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    h = logging.FileHandler(p, encoding="utf-8")
    h.setLevel(_file_level(current_level()) if level is None else level)
    h.setFormatter(JsonLinesFormatter(process or _state["name"]))
    root = logging.getLogger()
    root.addHandler(h)
    root.setLevel(min(root.level or logging.WARNING, h.level))
    return h


def setup(level: int | str = DEFAULT, jsonl_path: str | Path | None = None, process: str | None = None) -> None:
    """Configure the root logger: stderr at ``level``; JSON lines to ``jsonl_path`` at
    ``min(level, INFO)`` when given. Replaces what an earlier call installed (idempotent).

    Parameters
    ----------
    level : int or str
        A ``logging`` level or its name.
    jsonl_path : path, optional
        The JSON-lines file (appended to; its folder is created).
    process : str, optional
        The process's name in the JSON lines (default: Python's process name).
    """
    lvl = parse_level(level) if isinstance(level, str) else int(level)
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, _MARK, False):
            root.removeHandler(h)
            h.close()
    _state.update(level=lvl, name=process)
    err = _Stderr()
    err.setLevel(lvl)
    err.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S"))
    setattr(err, _MARK, True)
    root.addHandler(err)
    root.setLevel(lvl)
    if jsonl_path is not None:
        setattr(add_jsonl(jsonl_path, _file_level(lvl), process), _MARK, True)


def current_level() -> int:
    """The stderr level :func:`setup` set last (WARNING before any call)."""
    return int(_state["level"])


def child_env(log_dir: str | Path, level: int | None = None) -> dict[str, str]:
    """Environment for child processes: stderr at ``level`` (default :func:`current_level`), JSON
    lines to ``log_dir/<name>.jsonl``."""
    return {ENV_LEVEL: logging.getLevelName(current_level() if level is None else level),
            ENV_JSONL: str(Path(log_dir) / "{name}.jsonl")}


def setup_from_env(name: str) -> bool:
    """In a child process: :func:`setup` from the environment of :func:`child_env`, as process
    ``name`` (``TCLFLEET_LOG_NAME`` wins when set). False (nothing configured) without it; a bad
    level in the environment falls back to WARNING with a warning on stderr — a child must start."""
    level, jsonl = os.environ.get(ENV_LEVEL), os.environ.get(ENV_JSONL)
    if level is None and jsonl is None:
        return False
    name = os.environ.get(ENV_NAME) or name
    try:
        lvl = parse_level(level) if level is not None else DEFAULT
    except ValueError as e:
        print(f"{ENV_LEVEL}: {e}; using WARNING", file=sys.stderr)
        lvl = DEFAULT
    setup(lvl, jsonl.replace("{name}", name) if jsonl else None, process=name)
    return True
