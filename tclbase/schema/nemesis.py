"""The nemesis of a fleet scenario (``[[nemesis]]`` of :class:`~tclbase.schema.fleet.FleetScenarioFile`):
one class per fault kind, tagged by its ``fault`` name. Its fields are the fault's keys; its class
attributes say whether it needs emulated hosts and whether it perturbs the frequency consensus.
The schema, the nemesis (``tclfleet.fleet.nemesis``) and the checkers read these classes
(:data:`FAULTS`)."""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, Union

from msgspec import UNSET, Meta, Struct, UnsetType

from .faults import Ms, SkewPpm
from .frames import BYZ_ATTACKS
from .scenarios import MAX_FLEET, _Table
from .types import Probability, Seconds

FleetSize = Annotated[int, Meta(ge=1, le=MAX_FLEET)]
MAX_HOSTS = 16
HostIndex = Annotated[int, Meta(ge=0, lt=MAX_HOSTS)]


class _Fault(_Table, tag_field="fault", kw_only=True):
    """A ``[[nemesis]]`` entry: at ``t_s`` (< duration_s), the fault named by ``fault``, with its
    own keys (tclfleet/fleet/nemesis.py; absent: the nemesis's default). Counts are at most fleet.n.

    Each fault kind is one class below, tagged by its ``fault`` name: its fields are its keys, and
    two class attributes say whether it needs emulated hosts (``[hosts]``) and whether it perturbs
    the frequency consensus (the consensus checker waits for the fleet to settle after it; clocks,
    commands, keys and the coordinator do not). The schema, the nemesis and the checkers read
    these classes (:data:`FAULTS`)."""

    needs_hosts: ClassVar[bool] = False
    perturbs_consensus: ClassVar[bool] = False
    t_s: Seconds


# the keys of the faults (absent: the nemesis's default), each declared once
Duration = Annotated[Seconds, Meta(description="how long the fault lasts, s")] | UnsetType
DownS = Annotated[Seconds, Meta(description="how long the process stays down, s")] | UnsetType
RestartAfter = Annotated[Seconds, Meta(description="restart the killed agents after, s")] | UnsetType
Count = Annotated[FleetSize, Meta(description="agents hit (at most fleet.n)")] | UnsetType
HostKey = Annotated[HostIndex, Meta(description="the emulated host (0 … hosts.count − 1)")]
HostGroups = Annotated[list[Annotated[list[HostIndex], Meta(min_length=1, max_length=MAX_HOSTS)]],
                       Meta(min_length=2, max_length=MAX_HOSTS,
                            description="sets of hosts cut from each other (default: the first half against the rest)")]


class LinksFault(_Fault, tag="links", kw_only=True):
    """Every gossip link drops, delays, duplicates or reorders frames for ``duration_s``."""

    perturbs_consensus = True
    duration_s: Duration = UNSET
    drop: Annotated[Probability, Meta(description="probability a frame is dropped")] | UnsetType = UNSET
    delay_ms: Annotated[Ms, Meta(description="added delay, ms")] | UnsetType = UNSET
    jitter_ms: Annotated[Ms, Meta(description="delay jitter, ms")] | UnsetType = UNSET
    dist: Annotated[Literal["uniform", "normal"], Meta(description="jitter distribution")] | UnsetType = UNSET
    dup: Annotated[Probability, Meta(description="probability a frame is duplicated")] | UnsetType = UNSET
    reorder: Annotated[Probability, Meta(description="probability a frame is held back")] | UnsetType = UNSET
    reorder_ms: Annotated[Ms, Meta(description="how long a reordered frame is held back, ms")] | UnsetType = UNSET


class PartitionFault(_Fault, tag="partition", kw_only=True):
    """A random ``fraction`` of the live agents cut off from the rest for ``duration_s``."""

    perturbs_consensus = True
    duration_s: Duration = UNSET
    fraction: Annotated[Probability, Meta(description="fraction of the agents cut off")] | UnsetType = UNSET


class KillFault(_Fault, tag="kill", kw_only=True):
    """SIGKILL of ``count`` agents' processes (hosting ``processes``: exactly those thermostats;
    otherwise the workers hosting them); with ``restart_after_s`` they come back, same ids, fresh state."""

    perturbs_consensus = True
    count: Count = UNSET
    restart_after_s: RestartAfter = UNSET


class KillWorkerFault(_Fault, tag="kill_worker", kw_only=True):
    """SIGKILL of ``count`` whole worker processes."""

    perturbs_consensus = True
    count: Count = UNSET


class StopFault(_Fault, tag="stop", kw_only=True):
    """SIGSTOP of ``count`` agents' processes for ``duration_s``, then SIGCONT."""

    perturbs_consensus = True
    count: Count = UNSET
    duration_s: Duration = UNSET


class RouterRestartFault(_Fault, tag="router_restart", kw_only=True):
    """SIGKILL of the router (with ``[hosts]``: of ``host``), restarted on the same port after
    ``down_s``."""

    perturbs_consensus = True
    down_s: DownS = UNSET
    host: HostKey | UnsetType = UNSET


class CoordinatorRestartFault(_Fault, tag="coordinator_restart", kw_only=True):
    """The coordinator killed and restarted after ``down_s``."""

    down_s: DownS = UNSET


class SkewFault(_Fault, tag="skew", kw_only=True):
    """A clock offset and skew on ``count`` agents for ``duration_s``."""

    count: Count = UNSET
    duration_s: Duration = UNSET
    offset_s: Annotated[float, Meta(ge=-3600.0, le=3600.0, description="clock offset, s")] | UnsetType = UNSET
    skew_ppm: Annotated[SkewPpm, Meta(description="clock skew, ppm")] | UnsetType = UNSET


class ChurnFault(_Fault, tag="churn", kw_only=True):
    """``leave`` agents killed and ``join`` new ones started, wired to live neighbours."""

    perturbs_consensus = True
    leave: Annotated[FleetSize, Meta(description="agents leaving (at most fleet.n)")] | UnsetType = UNSET
    join: Annotated[FleetSize, Meta(description="agents joining (at most fleet.n)")] | UnsetType = UNSET


class ForgeFault(_Fault, tag="forge", kw_only=True):
    """``count`` forged and ``count`` replayed commands on the command key."""

    count: Count = UNSET


# packet-level faults of emulated hosts ([hosts]; tclfleet.fleet.netns)
class NetPartitionFault(_Fault, tag="net_partition", kw_only=True):
    """nftables drops between the ``groups`` of emulated hosts for ``duration_s``."""

    needs_hosts = perturbs_consensus = True
    duration_s: Duration = UNSET
    groups: HostGroups | UnsetType = UNSET
    action: Annotated[Literal["drop", "reject"], Meta(description=(
        "drop: silently (leases expire); reject: TCP reset / ICMP admin-prohibited (links close at once); "
        "default drop"))] | UnsetType = UNSET


class NetLossFault(_Fault, tag="net_loss", kw_only=True):
    """``percent`` of the packets into ``host`` dropped at random for ``duration_s``."""

    needs_hosts = perturbs_consensus = True
    host: HostKey
    duration_s: Duration = UNSET
    percent: Annotated[float, Meta(ge=0.0, le=100.0, description="packets dropped, %")] | UnsetType = UNSET
    peer: Annotated[HostIndex, Meta(description="only packets from this host")] | UnsetType = UNSET
    proto: Annotated[Literal["udp", "tcp"], Meta(description="only this protocol (default: every packet)")] | UnsetType = UNSET


class NetRateFault(_Fault, tag="net_rate", kw_only=True):
    """``host``'s link limited to ``kbit`` for ``duration_s``."""

    needs_hosts = perturbs_consensus = True
    host: HostKey
    kbit: Annotated[float, Meta(ge=8.0, le=1e7, description="bandwidth limit, kbit/s (tc tbf)")]
    duration_s: Duration = UNSET


class LinkDownFault(_Fault, tag="link_down", kw_only=True):
    """``host``'s link down for ``duration_s``, then up."""

    needs_hosts = perturbs_consensus = True
    host: HostKey
    duration_s: Duration = UNSET


class HostKillFault(_Fault, tag="host_kill", kw_only=True):
    """Every process of ``host`` killed; back after ``restart_after_s`` if given."""

    needs_hosts = perturbs_consensus = True
    host: HostKey
    restart_after_s: RestartAfter = UNSET


# hostile participants (tclfleet.fleet.nemesis, edge_agent.byzantine)
class ByzantineFault(_Fault, tag="byzantine", kw_only=True):
    """``count`` agents (or one whole worker's) turn hostile for ``duration_s``."""

    count: Count = UNSET
    attacks: Annotated[list[Literal[BYZ_ATTACKS]], Meta(  # type: ignore[valid-type]
        min_length=1, max_length=16,
        description="what the hostile agents do, dealt out among them in turn (default: every attack)")] | UnsetType = UNSET
    duration_s: Duration = UNSET
    worker: Annotated[bool, Meta(description=(
        "byzantine: every agent of one worker process turns hostile (a compromised host; count is then "
        "ignored)"))] | UnsetType = UNSET


class LeakedKeyFault(_Fault, tag="leaked_key", kw_only=True):
    """``count`` commands signed with the fleet's real key far in the future: every agent refuses them."""

    count: Count = UNSET


class RotateKeyFault(_Fault, tag="rotate_key", kw_only=True):
    """The coordinator signs with the fleet's next key from now on (every agent was given it)."""


#: every fault kind, in the order the docs list them
NEMESIS_FAULTS: tuple[type[_Fault], ...] = (
    LinksFault, PartitionFault, KillFault, KillWorkerFault, StopFault, RouterRestartFault, CoordinatorRestartFault,
    SkewFault, ChurnFault, ForgeFault, NetPartitionFault, NetLossFault, NetRateFault, LinkDownFault, HostKillFault,
    ByzantineFault, LeakedKeyFault, RotateKeyFault)
NemesisFault = Union[NEMESIS_FAULTS]  # noqa: UP007 - a union of a tuple of classes
FAULTS: dict[str, type[_Fault]] = {c.__struct_config__.tag: c for c in NEMESIS_FAULTS}   # fault name: its class
FAULT_KINDS = {k: tuple(f for f in c.__struct_fields__ if f != "t_s") for k, c in FAULTS.items()}   # its keys
NET_FAULTS = tuple(k for k, c in FAULTS.items() if c.needs_hosts)               # need [hosts]
CONSENSUS_FAULTS = frozenset(k for k, c in FAULTS.items() if c.perturbs_consensus)


def fault_kind(e: Struct) -> str:
    """The ``fault`` name of a nemesis entry."""
    return e.__struct_config__.tag


def fault_params(e: Struct) -> dict[str, Any]:
    """The keys a nemesis entry gives, besides ``t_s`` and ``fault``."""
    return {k: getattr(e, k) for k in e.__struct_fields__ if k != "t_s" and getattr(e, k) is not UNSET}
