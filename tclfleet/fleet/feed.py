"""The one thread that takes in what an :class:`coordinator.intake.Intake` queued, shared by the
harness's :class:`~tclfleet.fleet.observer.Observer` and the dashboard's
:class:`~tclfleet.dashboard.live.LiveFeed`: each queued item goes to ``handle``, and every
``sample_s`` the intake's P_agg sample (eq. (2)) to ``on_sample``. An item whose handling fails
is counted (``errors``, in the intake's counters) and logged, never fatal to the thread."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from coordinator.intake import Intake

log = logging.getLogger("tclfleet.fleet")


class FeedThread:
    def __init__(self, intake: Intake, handle: Callable[[tuple], Any], on_sample: Callable[[dict], Any],
                 sample_s: float, name: str, errors: str) -> None:
        self.intake, self.handle, self.on_sample = intake, handle, on_sample
        self.sample_s, self.errors = sample_s, errors
        self._running = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self) -> None:
        self._running = True
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread and wait at most ``timeout`` s for it (nothing to do if never started)."""
        self._running = False
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _loop(self) -> None:
        next_sample = time.monotonic() + self.sample_s
        while self._running:
            try:
                ev = self.intake.get(timeout=0.1)
            except queue.Empty:
                ev = None
            if ev is not None:
                try:
                    self.handle(ev)
                except Exception:   # one bad item must not stop the feed
                    self.intake.count(self.errors)
                    log.exception("%s: handling a %s item failed", self._thread.name, ev[0])
            if time.monotonic() >= next_sample:
                next_sample += self.sample_s
                self.on_sample(self.intake.sample())
