"""How far this agent's clock is from the fleet's, measured from the coordinator's signed
timestamps (the ``issued`` of every verified command and regulation signal).

A sample is ``local − issued``: the clock offset plus the frame's transit (never negative), so
the smallest sample of the last few is the best estimate of the offset (the filter NTP's clock
filter also starts from). A fetched command may be up to ``resign_s`` old, so one sample is not
judged: :meth:`ClockOffset.beyond` says ``False`` until ``MIN_SAMPLES`` fresh ones are in.
"""

from __future__ import annotations

from collections import deque

WINDOW = 8          # samples the minimum is taken over
MIN_SAMPLES = 3     # samples before the offset is judged
MAX_AGE_S = 600.0   # samples older than this (local s) are forgotten


class ClockOffset:
    def __init__(self) -> None:
        self.samples: deque[tuple[float, float]] = deque(maxlen=WINDOW)   # (local time, local − issued)

    def add(self, issued: float, local: float) -> None:
        self.samples.append((local, local - issued))

    def estimate(self, local: float) -> float | None:
        """The offset estimate, s (local clock − coordinator's), or ``None`` while unknown."""
        while self.samples and local - self.samples[0][0] > MAX_AGE_S:
            self.samples.popleft()
        if len(self.samples) < MIN_SAMPLES:
            return None
        return min(x for _, x in self.samples)

    def beyond(self, bound: float, local: float) -> bool:
        """Whether the measured offset exceeds ``bound`` s (``bound`` 0: never judged)."""
        if bound <= 0:
            return False
        off = self.estimate(local)
        return off is not None and abs(off) > bound
