"""What a restarted coordinator must keep, next to its sequence file (``<seq_file>.state.json``).

The fleet clock's epoch (a new one would jump every agent's phase) and when regulation started
(a restart resumes the signal where it is, not from its start).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .dispatch import IDLE


class RestartState:
    """The state file of a coordinator with a sequence file (none without one: nothing is kept).

    ``loaded`` is what the file held when the coordinator started (``{}`` when there was none); a
    corrupt file is a ``ValueError`` naming it, never silently a fresh epoch."""

    def __init__(self, seq_file: str | None) -> None:
        self.path = None if seq_file is None else Path(seq_file + ".state.json")
        self.loaded = _read(self.path)

    def write(self, epoch: float, regulator: Any = None) -> None:
        """Persist ``epoch`` and the start of ``regulator``'s signal (a
        :class:`coordinator.regulate.LiveRegulator`), atomically and synced."""
        if self.path is None:
            return
        st = {"epoch": epoch}
        reg = regulator
        if reg is not None and reg.t_start is not None and reg.signal.label != IDLE:
            st["reg_t_start"] = reg.t_start
        elif "reg_t_start" in self.loaded:   # a dispatch-only (idle) regulator keeps where a real signal was
            st["reg_t_start"] = self.loaded["reg_t_start"]
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as fh:
            json.dump(st, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)


def _read(path: Path | None) -> dict:
    if path is None or not path.exists():
        return {}
    try:
        st = json.loads(path.read_text())
        if not isinstance(st, dict) or not all(isinstance(st.get(k, 0.0), (int, float)) for k in ("epoch", "reg_t_start")):
            raise ValueError("epoch / reg_t_start must be numbers")
        return st
    except (OSError, ValueError) as e:
        raise ValueError(f"coordinator state file {path} is unreadable ({e}); remove it to start a new fleet clock") from None
