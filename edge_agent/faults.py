"""Fault injection on the receive path of an agent — application layer, seeded, counted.

This kernel has no ``tc netem``, so faults are applied where a gossip frame enters the agent,
after validation and before the consensus sees it: a frame may be dropped, cut off by a
partition, duplicated, delayed (latency + jitter) and held back (reordering). Delayed frames go
to the worker's delay heap and are delivered by its scheduler when due. A clock offset and skew
distort the agent's reading of the fleet clock.

Specificity: a ``links`` entry (src → dst) beats an ``agents`` entry (all links into dst), which
beats ``default``. Partitions cut every link with exactly one end inside ``members`` while
``start_s ≤ now − installed < end_s`` (wall seconds since the spec was installed). Liveliness is
not faulted: a partition models lost gossip, not a crash.

Scenario file / ctl message layout (TOML shown; the ctl map has the same keys)::

    [faults]
    seed = 7
    [faults.default]            # every incoming link
    drop = 0.2                  # probability
    delay_ms = 50.0             # mean latency
    jitter_ms = 25.0            # half-width (uniform) or standard deviation (normal)
    dist = "uniform"            # "uniform" | "normal"
    dup = 0.0                   # probability of one extra copy
    reorder = 0.0               # probability of holding a frame back by reorder_ms more
    reorder_ms = 100.0
    [faults.agents.a7]          # every link into agent a7
    drop = 0.5
    [[faults.links]]
    src = "a1"
    dst = "a2"
    drop = 1.0
    [[faults.partitions]]
    members = ["a1", "a2", "a3"]
    start_s = 5.0
    end_s = 10.0
    [faults.clock.default]      # or [faults.clock.<agent>]
    offset_s = 0.0
    skew_ppm = 0.0

Groups of any size in constant space (a fleet of 10,000 would not fit a list of members in one
ctl frame): ``group = {salt, max}`` selects every agent whose 64-bit :func:`group_hash` of
``(salt, id)`` is ``<= max``. A sender that knows the live set picks exactly ``count`` of them by
taking the ``count``-th smallest hash as ``max`` (:func:`select_group`); every agent decides its
own membership and its neighbours' from the rule alone::

    [[faults.partitions]]
    group = {salt = 12345, max = 9223372036854775807}   # instead of members: about half the fleet
    end_s = 10.0
    [[faults.clock_groups]]     # a clock fault on a group; an explicit [faults.clock.<agent>] wins
    salt = 99
    max = 184467440737095516
    offset_s = 0.3
    skew_ppm = 200.0
"""

from __future__ import annotations

import hashlib
import random
from dataclasses import dataclass, field
from typing import Any

from tclbase.schema import SchemaError, convert
from tclbase.schema.faults import MAX_HASH, ClockFault, FaultsTable, LinkFault

__all__ = ["FaultSpecError", "LinkFault", "ClockFault", "Group", "Partition", "ClockGroup", "FaultSpec",
           "FaultInjector", "group_hash", "select_group", "MAX_HASH", "INJECT_COUNTERS"]


class FaultSpecError(ValueError):
    """A fault specification is invalid (message names the field)."""




def group_hash(salt: int, name: str) -> int:
    """The 64-bit hash that places agent ``name`` in the groups of ``salt`` (BLAKE2b, reproducible)."""
    return int.from_bytes(hashlib.blake2b(f"{salt}:{name}".encode(), digest_size=8).digest(), "big")


def select_group(salt: int, pool: list[str], count: int) -> tuple[dict[str, int], list[str]]:
    """A group rule ``{"salt", "max"}`` selecting exactly ``count`` agents of ``pool`` (the ``count``
    smallest hashes; a uniformly random subset for a random salt), and those members."""
    if count <= 0 or not pool:
        raise ValueError("a group needs count >= 1 and a non-empty pool")
    ranked = sorted((group_hash(salt, a), a) for a in set(pool))
    hi = ranked[min(count, len(ranked)) - 1][0]
    return {"salt": int(salt), "max": hi}, sorted(a for h, a in ranked if h <= hi)


@dataclass(frozen=True)
class Group:
    """Agents whose :func:`group_hash` under ``salt`` is at most ``max``."""

    salt: int
    max: int

    def __contains__(self, name: str) -> bool:
        return group_hash(self.salt, name) <= self.max


@dataclass(frozen=True)
class Partition:
    """Agents cut off from the rest: an explicit set of ``members``, or a :class:`Group` rule."""

    members: frozenset[str]
    start_s: float
    end_s: float
    group: Group | None = None

    def __contains__(self, name: str) -> bool:
        return name in self.members or (self.group is not None and name in self.group)


@dataclass(frozen=True)
class ClockGroup:
    group: Group
    fault: ClockFault


@dataclass(frozen=True)
class FaultSpec:
    """Everything injectable, for a whole fleet (each agent applies the part that concerns it)."""

    seed: int = 0
    default: LinkFault = field(default_factory=LinkFault)
    agents: dict[str, LinkFault] = field(default_factory=dict)
    links: dict[tuple[str, str], LinkFault] = field(default_factory=dict)
    partitions: tuple[Partition, ...] = ()
    clock: dict[str, ClockFault] = field(default_factory=dict)
    clock_groups: tuple[ClockGroup, ...] = ()

    @classmethod
    def from_dict(cls, d: Any) -> FaultSpec:
        """A ``[faults]`` table or a ctl ``faults`` map, validated against
        :class:`tclbase.schema.faults.FaultsTable` (or one already decoded, by ``wire.decode_ctl``);
        raises :class:`FaultSpecError` naming the field."""
        if d is None:
            return cls()
        if not isinstance(d, FaultsTable):
            try:
                d = convert(d, FaultsTable, "faults")
            except SchemaError as e:
                raise FaultSpecError(str(e)) from None
        parts = tuple(Partition(frozenset(p.members or ()), float(p.start_s), float(p.end_s),
                                Group(p.group.salt, p.group.max) if p.group is not None else None)
                      for p in d.partitions)
        links = {(e.src, e.dst): LinkFault(e.drop, e.delay_ms, e.jitter_ms, e.dist, e.dup, e.reorder, e.reorder_ms)
                 for e in d.links}
        cgroups = tuple(ClockGroup(Group(g.salt, g.max), ClockFault(g.offset_s, g.skew_ppm)) for g in d.clock_groups)
        return cls(seed=d.seed, default=d.default, agents=dict(d.agents), links=links, partitions=parts,
                   clock=dict(d.clock), clock_groups=cgroups)

    def clock_for(self, agent: str) -> ClockFault:
        """An explicit ``clock.<agent>`` entry, else the first clock group holding the agent, else ``default``."""
        if agent in self.clock:
            return self.clock[agent]
        for g in self.clock_groups:
            if agent in g.group:
                return g.fault
        return self.clock.get("default") or ClockFault()

    def clock_faults(self) -> list[tuple[str, ClockFault]]:
        """Every clock fault of the spec, named by where it sits (``clock.<key>``, ``clock_groups[i]``)."""
        return [(f"clock.{k}", v) for k, v in self.clock.items()] + \
            [(f"clock_groups[{i}]", g.fault) for i, g in enumerate(self.clock_groups)]


INJECT_COUNTERS = ("inj_drop", "inj_partition", "inj_dup", "inj_delay", "inj_reorder")


class FaultInjector:
    """The receive-path fault layer of one agent (``dst``), seeded by ``(spec.seed, dst)``."""

    def __init__(self, dst: str, spec: FaultSpec, installed: float) -> None:
        self.dst = dst
        self.spec = spec
        self.installed = installed
        # a string seed is hashed with SHA-512 by random.Random: reproducible across runs and hosts
        self.rng = random.Random(f"{spec.seed}:{dst}")
        self._mine = spec.agents.get(dst, spec.default)
        self._links = {src: lf for (src, d), lf in spec.links.items() if d == dst}
        self._parts = [p for p in spec.partitions]
        self._me_in = [dst in p for p in self._parts]
        self._in: list[dict[str, bool]] = [{} for _ in self._parts]   # membership of the sources seen
        self.enabled = bool(self._mine.active or any(lf.active for lf in self._links.values()) or self._parts)
        self.clock = spec.clock_for(dst)
        self.counts = dict.fromkeys(INJECT_COUNTERS, 0)

    def _member(self, i: int, p: Partition, src: str) -> bool:
        seen = self._in[i]
        m = seen.get(src)
        if m is None:
            if len(seen) > 4096:   # a fault layer faces its neighbours: this only bounds a flood of names
                seen.clear()
            m = seen[src] = src in p
        return m

    def decide(self, src: str, now: float) -> list[float]:
        """Delays (s) of the copies of one frame from ``src`` to deliver; empty: dropped."""
        if not self.enabled:
            return [0.0]
        c = self.counts
        if self._parts:
            el = now - self.installed
            for i, p in enumerate(self._parts):
                if p.start_s <= el < p.end_s and self._member(i, p, src) != self._me_in[i]:
                    c["inj_partition"] += 1
                    return []
        lf = self._links.get(src, self._mine)
        rnd = self.rng.random
        if lf.drop and rnd() < lf.drop:
            c["inj_drop"] += 1
            return []
        copies = 1
        if lf.dup and rnd() < lf.dup:
            c["inj_dup"] += 1
            copies = 2
        out = []
        for _ in range(copies):
            d = lf.delay_ms
            if lf.jitter_ms:
                if lf.dist == "uniform":
                    d += (2.0 * rnd() - 1.0) * lf.jitter_ms
                else:
                    d += self.rng.gauss(0.0, lf.jitter_ms)
            if lf.reorder and rnd() < lf.reorder:
                c["inj_reorder"] += 1
                d += lf.reorder_ms
            d = max(d, 0.0) * 1e-3
            if d > 0:
                c["inj_delay"] += 1
            out.append(d)
        return out
