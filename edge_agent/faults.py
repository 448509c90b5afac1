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
import math
import random
from dataclasses import dataclass, field
from typing import Any

from .keys import NAME_RE

_LINK_KEYS = {"drop", "delay_ms", "jitter_ms", "dist", "dup", "reorder", "reorder_ms"}
_MAX_DELAY_MS = 60_000.0


class FaultSpecError(ValueError):
    """A fault specification is invalid (message names the field)."""


def _prob(d: dict, key: str) -> float:
    x = d.get(key, 0.0)
    if type(x) not in (int, float) or not (0.0 <= x <= 1.0):
        raise FaultSpecError(f"{key} must be a probability in [0, 1], got {x!r}")
    return float(x)


def _ms(d: dict, key: str, default: float = 0.0) -> float:
    x = d.get(key, default)
    if type(x) not in (int, float) or not math.isfinite(x) or not (0.0 <= x <= _MAX_DELAY_MS):
        raise FaultSpecError(f"{key} must be in [0, {_MAX_DELAY_MS:g}] ms, got {x!r}")
    return float(x)


def _name(x: Any, what: str) -> str:
    if type(x) is not str or not NAME_RE.match(x):
        raise FaultSpecError(f"{what} must be an agent name, got {x!r}")
    return x


@dataclass(frozen=True)
class LinkFault:
    """Faults of one directed link (or a set of links)."""

    drop: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    dist: str = "uniform"
    dup: float = 0.0
    reorder: float = 0.0
    reorder_ms: float = 100.0

    @classmethod
    def from_dict(cls, d: Any, where: str) -> LinkFault:
        if not isinstance(d, dict):
            raise FaultSpecError(f"{where} must be a table")
        extra = set(d) - _LINK_KEYS - ({"src", "dst"} if where == "links" else set())
        if extra:
            raise FaultSpecError(f"{where}: unknown key(s) {sorted(map(str, extra))}")
        dist = d.get("dist", "uniform")
        if dist not in ("uniform", "normal"):
            raise FaultSpecError(f"{where}.dist must be 'uniform' or 'normal', got {dist!r}")
        return cls(drop=_prob(d, "drop"), delay_ms=_ms(d, "delay_ms"), jitter_ms=_ms(d, "jitter_ms"), dist=dist,
                   dup=_prob(d, "dup"), reorder=_prob(d, "reorder"), reorder_ms=_ms(d, "reorder_ms", 100.0))

    @property
    def active(self) -> bool:
        return bool(self.drop or self.delay_ms or self.jitter_ms or self.dup or self.reorder)


MAX_HASH = (1 << 64) - 1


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

    @classmethod
    def from_dict(cls, d: Any, where: str) -> Group:
        if not isinstance(d, dict) or set(d) != {"salt", "max"}:
            raise FaultSpecError(f"{where} must be a table with exactly salt and max")
        salt, hi = d["salt"], d["max"]
        if type(salt) is not int or not 0 <= salt < 2**63:
            raise FaultSpecError(f"{where}.salt must be an int in [0, 2^63), got {salt!r}")
        if type(hi) is not int or not 0 <= hi <= MAX_HASH:
            raise FaultSpecError(f"{where}.max must be an int in [0, 2^64), got {hi!r}")
        return cls(salt, hi)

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
class ClockFault:
    offset_s: float = 0.0
    skew_ppm: float = 0.0

    @classmethod
    def from_dict(cls, d: Any, where: str) -> ClockFault:
        if not isinstance(d, dict) or set(d) - {"offset_s", "skew_ppm"}:
            raise FaultSpecError(f"{where} must be a table with offset_s and/or skew_ppm")
        off, skew = d.get("offset_s", 0.0), d.get("skew_ppm", 0.0)
        for k, v, lim in (("offset_s", off, 1e9), ("skew_ppm", skew, 1e5)):
            if type(v) not in (int, float) or not math.isfinite(v) or abs(v) > lim:
                raise FaultSpecError(f"{where}.{k} must be a finite number within ±{lim:g}, got {v!r}")
        return cls(float(off), float(skew))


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
        """Strict parse of a ``[faults]`` table or a ctl ``faults`` map (raises :class:`FaultSpecError`)."""
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise FaultSpecError("faults must be a table")
        extra = set(d) - {"seed", "default", "agents", "links", "partitions", "clock", "clock_groups"}
        if extra:
            raise FaultSpecError(f"faults: unknown key(s) {sorted(map(str, extra))}")
        seed = d.get("seed", 0)
        if type(seed) is not int or not 0 <= seed < 2**63:
            raise FaultSpecError(f"faults.seed must be a non-negative int, got {seed!r}")
        default = LinkFault.from_dict(d.get("default", {}), "default")
        agents_d = d.get("agents", {})
        if not isinstance(agents_d, dict) or len(agents_d) > 100_000:
            raise FaultSpecError("faults.agents must be a table of agent tables")
        agents = {_name(k, "faults.agents key"): LinkFault.from_dict(v, f"agents.{k}") for k, v in agents_d.items()}
        links_l = d.get("links", [])
        if not isinstance(links_l, list) or len(links_l) > 100_000:
            raise FaultSpecError("faults.links must be a list of tables with src and dst")
        links = {}
        for e in links_l:
            if not isinstance(e, dict):
                raise FaultSpecError("faults.links entries must be tables")
            links[(_name(e.get("src"), "links.src"), _name(e.get("dst"), "links.dst"))] = LinkFault.from_dict(e, "links")
        parts = []
        for where, p in _table_list(d, "partitions"):
            if not isinstance(p, dict) or set(p) - {"members", "group", "start_s", "end_s"} \
                    or ("members" in p) == ("group" in p) \
                    or ("members" in p and not isinstance(p["members"], list)):
                raise FaultSpecError(f"{where} needs members (list) or group ({{salt, max}}), and start_s, end_s")
            s, e = p.get("start_s", 0.0), p.get("end_s", math.inf)
            if type(s) not in (int, float) or type(e) not in (int, float) or not (0 <= s <= e) or math.isnan(e):
                raise FaultSpecError(f"{where}: interval must satisfy 0 <= start_s <= end_s, got {s!r}, {e!r}")
            group = Group.from_dict(p["group"], f"{where}.group") if "group" in p else None
            members = frozenset(_name(m, f"{where}.members entry") for m in p.get("members", []))
            parts.append(Partition(members, float(s), float(e), group))
        clock_d = d.get("clock", {})
        if not isinstance(clock_d, dict):
            raise FaultSpecError("faults.clock must be a table")
        clock = {(_name(k, "faults.clock key") if k != "default" else k): ClockFault.from_dict(v, f"clock.{k}")
                 for k, v in clock_d.items()}
        cgroups = []
        for where, g in _table_list(d, "clock_groups"):
            if not isinstance(g, dict):
                raise FaultSpecError(f"{where} must be a table with salt, max, offset_s, skew_ppm")
            cgroups.append(ClockGroup(Group.from_dict({k: g[k] for k in ("salt", "max") if k in g}, where),
                                      ClockFault.from_dict({k: v for k, v in g.items() if k not in ("salt", "max")},
                                                           where)))
        return cls(seed=seed, default=default, agents=agents, links=links, partitions=tuple(parts), clock=clock,
                   clock_groups=tuple(cgroups))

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


def _table_list(d: dict, key: str, limit: int = 1000) -> list[tuple[str, Any]]:
    """``d[key]`` (default empty) as ``(where, entry)`` pairs, ``where`` naming the entry; a list
    of at most ``limit`` entries, else :class:`FaultSpecError` naming the field."""
    entries = d.get(key, [])
    if not isinstance(entries, list) or len(entries) > limit:
        raise FaultSpecError(f"faults.{key} must be a list of at most {limit} tables")
    return [(f"{key}[{i}]", e) for i, e in enumerate(entries)]
