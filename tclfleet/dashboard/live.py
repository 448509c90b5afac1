"""A running fleet as records for a board, heard over Zenoh (``tclfleet dashboard --connect``).

One client session to the fleet's router(s) takes in telemetry, liveliness and hellos through the
coordinator's intake (:class:`coordinator.intake.Intake`: bounded inbox, the wire validator, drop
counters), and hears the coordinator's command and signal frames. With the fleet's public key
(``--command-key``) each frame is verified as the agents verify it: valid ones are shown as commands,
forged or replayed ones as rejected. Without it the page shows only what the agents report applying
and rejecting (their telemetry counters), never an unverified frame as a command. P_agg and the live
count are sampled every ``sample_s`` (eq. (2), as the coordinator computes it).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from coordinator.intake import HeardCommands, Intake
from tclbase import keyexpr
from tclfleet.fleet.feed import FeedThread

from .board import Board


class LiveFeed:
    """Feed ``board`` from fleet ``fleet`` through a Zenoh session made by ``zenoh_config()``."""

    def __init__(self, board: Board, fleet: str, zenoh_config: Callable[[], Any], key: Any = None,
                 sample_s: float = 0.5) -> None:
        self.board = board
        self.fleet = fleet
        self._zcfg = zenoh_config
        self.sample_s = sample_s
        self.intake = Intake(fleet, board.feed)
        self.heard = HeardCommands(key, fleet) if key is not None else None
        self._session = None
        self._decls: list[Any] = []
        self._feed = FeedThread(self.intake, self._handle, lambda rec: board.feed("sample", rec), sample_s,
                                "dashboard-feed", "dashboard_errors")

    def start(self) -> LiveFeed:
        from tclbase.zsession import open_session

        self._session = open_session(self._zcfg)
        extra = {"cmd": keyexpr.cmd_state(self.fleet), "sig": keyexpr.cmd_signal(self.fleet)} if self.heard else None
        self._decls = self.intake.subscribe(self._session, extra=extra)
        self._feed.start()
        return self

    def _handle(self, ev: tuple) -> None:
        if ev[0] in Intake.KINDS:
            self.intake.handle(ev)
        else:
            rk, rec, _ = self.heard.record(ev[0], ev[1], ev[2])
            self.board.feed(rk, rec)

    def stop(self) -> None:
        self._feed.stop()
        from tclbase.zsession import close_session

        close_session(self._session, self._decls)
        self._session = None
