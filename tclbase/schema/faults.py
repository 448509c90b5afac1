"""The fault spec, declared once: the ``[faults]`` table of an agent's TOML, of a fleet scenario's
phases, and the ``faults`` map of a ctl frame (``edge_agent.faults`` applies it).

Link faults are applied by the receiving agent to what it hears: ``drop``, ``dup`` and
``reorder`` are probabilities per frame, delays are in ms."""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta, Struct, field

from .core import invalid
from .types import Name, Probability

MAX_DELAY_MS = 60_000.0
MAX_HASH = (1 << 64) - 1
# sizes a fault spec may have, in a file as in a ctl frame (≤ 64 KiB): larger groups of agents are
# named by a group rule ({salt, max}: constant size), never by listing them
MAX_MEMBERS = 4096           # names in one partition's members, links entries
MAX_TABLE = 256              # entries of the agents and clock tables
MAX_RULES = 1000             # partitions / clock groups

Ms = Annotated[float, Meta(ge=0.0, le=MAX_DELAY_MS, description="ms")]
Salt = Annotated[int, Meta(ge=0, le=2**63 - 1)]
HashMax = Annotated[int, Meta(ge=0)]     # ≤ MAX_HASH (2^64 - 1): checked in __post_init__ (msgspec bounds are int64)
OffsetS = Annotated[float, Meta(ge=-1e9, le=1e9, description="clock offset, s")]
SkewPpm = Annotated[float, Meta(ge=-1e5, le=1e5, description="clock skew, ppm")]


class LinkFault(Struct, forbid_unknown_fields=True, frozen=True):
    """Faults of one directed link (or a set of links)."""

    drop: Probability = 0.0
    delay_ms: Ms = 0.0
    jitter_ms: Ms = 0.0
    dist: Literal["uniform", "normal"] = "uniform"
    dup: Probability = 0.0
    reorder: Probability = 0.0
    reorder_ms: Ms = 100.0

    @property
    def active(self) -> bool:
        return bool(self.drop or self.delay_ms or self.jitter_ms or self.dup or self.reorder)


class Link(LinkFault, frozen=True):
    """A ``[[faults.links]]`` entry: the faults of the link ``src`` → ``dst``."""

    src: Name = ""
    dst: Name = ""

    def __post_init__(self) -> None:
        if not self.src or not self.dst:
            raise invalid("schema", "src" if not self.src else "dst", "every link names src and dst")


class Group(Struct, forbid_unknown_fields=True, frozen=True):
    """Agents whose ``group_hash`` under ``salt`` is at most ``max`` (edge_agent.faults.select_group)."""

    salt: Salt
    max: HashMax

    def __post_init__(self) -> None:
        _hash_max(self.max)


def _hash_max(x: int) -> None:
    if x > MAX_HASH:
        raise invalid("range", "max", f"must be < 2^64, got {x}")


class PartitionRule(Struct, forbid_unknown_fields=True, frozen=True):
    """Agents cut off from the rest between ``start_s`` and ``end_s`` (fleet clock): an explicit
    list of ``members`` or a :class:`Group` rule (exactly one of them)."""

    members: Annotated[list[Name], Meta(max_length=MAX_MEMBERS)] | None = None
    group: Group | None = None
    start_s: Annotated[float, Meta(ge=0.0)] = 0.0
    end_s: Annotated[float, Meta(ge=0.0)] = float("inf")

    def __post_init__(self) -> None:
        if (self.members is None) == (self.group is None):
            raise invalid("schema", "members", "give members (a list) or group ({salt, max}), not both")
        if self.end_s < self.start_s:
            raise invalid("range", "end_s", f"{self.end_s!r} < start_s {self.start_s!r}")


class ClockFault(Struct, forbid_unknown_fields=True, frozen=True):
    offset_s: OffsetS = 0.0
    skew_ppm: SkewPpm = 0.0


class ClockGroupRule(Struct, forbid_unknown_fields=True, frozen=True):
    """A clock fault for the agents of a :class:`Group` rule."""

    salt: Salt
    max: HashMax
    offset_s: OffsetS = 0.0
    skew_ppm: SkewPpm = 0.0

    def __post_init__(self) -> None:
        _hash_max(self.max)


class FaultsTable(Struct, forbid_unknown_fields=True, frozen=True):
    """Everything injectable, for a whole fleet (each agent applies the part that concerns it).
    ``clock`` maps agent names (or ``"default"``) to clock faults."""

    seed: Annotated[int, Meta(ge=0, le=2**63 - 1)] = 0
    default: LinkFault = field(default_factory=LinkFault)
    agents: Annotated[dict[Name, LinkFault], Meta(max_length=MAX_TABLE)] = field(default_factory=dict)
    links: Annotated[list[Link], Meta(max_length=MAX_MEMBERS)] = field(default_factory=list)
    partitions: Annotated[list[PartitionRule], Meta(max_length=MAX_RULES)] = field(default_factory=list)
    clock: Annotated[dict[Name, ClockFault], Meta(max_length=MAX_TABLE)] = field(default_factory=dict)
    clock_groups: Annotated[list[ClockGroupRule], Meta(max_length=MAX_RULES)] = field(default_factory=list)
