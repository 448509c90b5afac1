"""What a receiver believes about the fleet (:class:`FleetView`), and the figures that follow from it.

The view is filled by :class:`coordinator.intake.Intake` and read under the intake's ``lock``;
its methods only read it, so call them under that lock too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

FREF_TRIM = 0.1   # fraction of the announced frequencies dropped at each end for the consensus anchor
FREF_AGREE = 0.001   # the plain mean is the anchor while it lies this close (relative) to the trimmed one


@dataclass
class FleetView:
    """What a receiver currently believes about the fleet (read under the intake's ``lock``)."""

    live: set[str] = field(default_factory=set)
    slots: dict[str, int] = field(default_factory=dict)
    alpha: float = 0.0
    latest: dict[str, dict] = field(default_factory=dict)   # agent -> last telemetry map
    info: dict[str, dict] = field(default_factory=dict)     # agent -> {P, d, fnat} from its hello
    counters: dict[str, int] = field(default_factory=dict)
    commands: int = 0
    last_seq: int = -1

    def power(self) -> tuple[float, float]:
        """(Σ P d, Σ P) of the live agents from their hellos (telemetry's rated P and own d as
        fallback), kW: the baseline and the rated power a signal frame carries."""
        base = rated = 0.0
        for a in self.live:
            inf = self.info.get(a)
            tm = self.latest.get(a)
            if inf is not None:
                base += inf["P"] * inf["d"]
                rated += inf["P"]
            elif tm is not None and "Prated" in tm:
                base += tm["Prated"] * tm["dnat"]
                rated += tm["Prated"]
        return base, rated

    def reference_frequency(self) -> float | None:
        """The consensus anchor the commands carry (``fref``, Hz): the mean of the natural
        frequencies the live agents announced in their hellos, trimmed by
        :data:`FREF_TRIM` of them at each end so a minority announcing extremes moves it little
        (``None`` until at least half the live agents are known)."""
        fn = sorted(self.info[a]["fnat"] for a in self.live if a in self.info)
        if not fn or len(fn) * 2 < len(self.live):
            return None
        k = int(len(fn) * FREF_TRIM)
        kept = fn[k:len(fn) - k] or fn
        trimmed, mean = sum(kept) / len(kept), sum(fn) / len(fn)
        # an honest fleet's exact mean (what its consensus converges to) unless the extremes pull
        # it away from the trimmed one: then the trimmed mean
        return float(mean if abs(mean - trimmed) <= FREF_AGREE * trimmed else trimmed)

    def slots_in_force(self, live: set[str]) -> dict[str, int]:
        """The slots the ``live`` agents report running under (a coordinator restarted over a
        running fleet), if they form one valid layout; else ``{}``."""
        got = {a: self.latest[a].get("slot") for a in live if a in self.latest}
        if not live or len(got) != len(live) or any(self.latest[a].get("mode") not in ("desync", "regulate")
                                                     for a in got):
            return {}
        if sorted(got.values()) != list(range(len(got))):
            return {}
        return {a: int(k) for a, k in got.items()}
