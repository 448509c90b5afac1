"""Every frame on the wire, declared once: the agent's msgpack frames (``edge_agent.wire``), the
signed command envelope and its payloads (``edge_agent`` verification), the fault spec a ctl frame
carries.

Each frame is a msgpack **map** with string keys. The agent's own frames carry ``"k"`` (the kind:
the Struct's tag) and ``"v"`` (the schema version, 1); receivers decode them with
:func:`tclbase.schema.core.decode_msgpack`, count the :class:`~tclbase.schema.core.SchemaError`
reason of a bad one and drop it. ``edge_agent/PROTOCOL.md`` shows these tables, generated from the
declarations here (``tests/test_schema.py`` checks that they agree).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from msgspec import UNSET, Meta, Struct, UnsetType

from tclbase.modes import MODES

from .core import invalid
from .faults import FaultsTable
from .types import (
    KW,
    MAX_FREQ,
    MAX_INT,
    MAX_NEIGHBOURS,
    MAX_SUM,
    NAME_RULE,
    Celsius,
    Count,
    FleetTime,
    Fraction,
    Hz,
    KeyName,
    Name,
    Names,
    Rad,
    SignedInt,
    SignedSum,
    Sum,
    UnixTime,
    first_bad_name,
)

VERSION = 1
Version = Annotated[Literal[1], Meta(description="schema version")]
Mode = Literal[MODES]  # type: ignore[valid-type]  # the operating modes, tclbase.modes

# ------------------------------------------------------------------------- sizes, bytes per frame
MAX_GOSSIP_BYTES = 256
MAX_GOSSIP_TOTALS_BYTES = 768   # a gossip frame that also carries the regulation totals' sums
MAX_TOTALS = 48                 # length of that vector (regulation uses 2 grids of 10 + 3)
MAX_TELEMETRY_BYTES = 4096
MAX_HELLO_BYTES = 16384
MAX_CTL_BYTES = 65536
MAX_COUNTERS = 128
# host transport (shared-session workers, PROTOCOL.md §1): a batch of gossip frames, a roster
MAX_BATCH_FRAMES = 256
MAX_BATCH_BYTES = MAX_BATCH_FRAMES * (MAX_GOSSIP_TOTALS_BYTES + 80)
MAX_ROSTER = 16_384
MAX_GRANT_BYTES = MAX_ROSTER * 72 + 1024     # a signed host grant (edge_agent.grants) naming as many ids
MAX_ROSTER_BYTES = MAX_ROSTER * 72 + MAX_GRANT_BYTES

GOSSIP_RATIO, GOSSIP_LAPLACE = 0, 1


class _Frame(Struct, forbid_unknown_fields=True):
    """A frame of the agents' protocol. (``k`` is a required field of each kind, not a msgspec
    tag: a Struct decoded on its own accepts a frame without its tag.)

    Attributes
    ----------
    k
        The kind of frame.
    """

    v: Version


class _AgentFrame(_Frame):
    """A frame an agent sends about itself."""

    src: Annotated[Name, Meta(description="the sending agent's id; must equal the <id> of the key expression")]
    ts: Annotated[UnixTime, Meta(description="the sender's wall clock at send, unix s (end-to-end lag)")]


class Gossip(_AgentFrame):
    """Gossip v1, from one agent to its neighbours. Ratio mode (``m = 0``): ``y``, ``z`` are the
    sender's running sums σ, τ of ratio consensus (Hadjicostis et al., IEEE TAC 2016), ``w`` the
    running sums of the regulation totals sharing ``z``. Laplace mode (``m = 1``, eq. (10)): ``y``
    is the sender's frequency, ``z = 1``."""

    k: Literal["g"]
    r: Annotated[Count, Meta(description="consensus round (restart epoch, PROTOCOL.md §3)")]
    q: Annotated[Count, Meta(description="sequence number within the round (starts at 1)")]
    m: Annotated[Literal[0, 1], Meta(description="algorithm, 0 ratio, 1 Laplace; must match the receiver's")]
    y: Annotated[Sum, Meta(description="ratio: running sum σ; Laplace: the frequency, Hz (≤ 1000)")]
    z: Annotated[Sum, Meta(description="ratio: running sum τ; Laplace: exactly 1")]
    w: Annotated[list[SignedSum], Meta(min_length=1, max_length=MAX_TOTALS, description=(
        "ratio mode with [consensus] totals: running sums of the regulation totals, sharing z "
        "(the frame may then be up to 768 bytes)"))] | UnsetType = UNSET

    def __post_init__(self) -> None:
        if self.m == GOSSIP_LAPLACE:
            if self.w is not UNSET:
                raise invalid("schema", "w", "totals only in ratio mode")
            if self.y > MAX_FREQ:
                raise invalid("range", "y", f"a Laplace frequency must be <= {MAX_FREQ:g} Hz")
            if self.z != 1.0:
                raise invalid("range", "z", "must be 1 in Laplace mode")


class Consensus(Struct, forbid_unknown_fields=True):
    """The consensus state an agent reports."""

    y: Annotated[SignedSum, Meta(description="running sum σ (ratio) or the value (Laplace)")]
    z: Annotated[SignedSum, Meta(description="running sum τ (ratio), 1 (Laplace)")]
    r: Annotated[Count, Meta(description="consensus round")]
    D: Annotated[Annotated[int, Meta(ge=0, le=MAX_NEIGHBOURS)], Meta(description="live neighbours (out-degree)")]
    est: Annotated[SignedSum, Meta(description="the frequency estimate, Hz")]


Counters = Annotated[dict[Annotated[str, Meta(max_length=64)], Count], Meta(max_length=MAX_COUNTERS)]
# the regulation flexibility offered (down, up), kW; -1: none
Offer = Annotated[list[Annotated[float, Meta(ge=-1.0, le=MAX_SUM)]], Meta(min_length=2, max_length=2)]


class Telemetry(_AgentFrame):
    """Telemetry v1, an agent's state (for the coordinator and the harness).

    Attributes
    ----------
    t
        Fleet clock at the start of the last control tick, s.
    s
        Switch state (last sample), ON = 1.
    T
        Temperature, °C.
    f
        Consensus estimate of the fleet's mean natural frequency, Hz (eq. (10)).
    fnat
        Natural frequency, Hz.
    P
        Power drawn now, kW (s · P).
    mode
        Operating mode (tclbase.modes).
    alpha
        Phase separation in force, rad.
    slot
        Phase slot in force.
    guard
        Comfort guard: −1 forcing OFF, 0 free, +1 forcing ON.
    ovr
        Comfort-guard overrides so far.
    cnt
        Counters (names in PROTOCOL.md).
    duty
        Duty cycle in force (the duty channel's d′; the own d when unregulated).
    dnat
        The TCL's own duty cycle d.
    Prated
        Rated power, kW.
    lock
        Control ticks in which the compressor lock-out held back a switch.
    offer
        The fleet capacity up / down this agent estimates it can hold, kW (−1: unknown).
    E
        Energy drawn since start, kWh (P_agg over a window is ΣΔE/Δt).
    Ts
        Set point of the local thermostat, °C (its deadband is centred on it); absent from
        agents older than the MQTT gateway, which then shows no set point.
    fl
        The frequency the law ran at in its last tick, Hz: ``f`` kept inside the plausible band
        and, with ``[consensus.defences]`` and a signed ``fref``, within ``anchor_tol`` of it
        (PROTOCOL.md §3); absent from older agents (then ``f``).
    Ta
        The ambient the TCL sees now, °C (agents following a weather series only,
        ``edge_agent.agent_weather``; their ``fnat`` and ``dnat`` are then the natural cycle now).
    base
        This agent's estimate of the fleet's baseline Σ P d now, kW, from the gossiped totals
        (agents following a weather series that gossip the totals; absent while unknown).
    cons
        The consensus state (:class:`Consensus`).
    """

    k: Literal["tm"]
    t: FleetTime
    s: Literal[0, 1]
    T: Celsius
    f: Hz
    fnat: Hz
    P: KW
    mode: Mode
    alpha: Rad
    slot: SignedInt
    guard: Annotated[int, Meta(ge=-1, le=1)]
    ovr: Count
    cons: Consensus
    cnt: Counters
    duty: Fraction
    dnat: Fraction
    Prated: KW
    lock: Count
    offer: Offer
    E: Sum
    Ts: Celsius | UnsetType = UNSET
    fl: Hz | UnsetType = UNSET
    Ta: Celsius | UnsetType = UNSET
    base: Sum | UnsetType = UNSET


class Hello(_AgentFrame):
    """Hello v1: an agent announcing itself (natural cycle, neighbours) on start and every
    ``hello_period_s``."""

    k: Literal["hello"]
    fnat: Annotated[Hz, Meta(description="natural frequency, Hz")]
    d: Annotated[Fraction, Meta(description="natural duty cycle")]
    P: Annotated[KW, Meta(description="rated power, kW")]
    nbrs: Annotated[Names, Meta(description="neighbours (distinct)")]
    ver: Annotated[Annotated[str, Meta(max_length=32)], Meta(description="tclfleet version")]

    def __post_init__(self) -> None:
        _distinct(self.nbrs, "nbrs")


# what a hostile agent of the Byzantine nemesis does (edge_agent.byzantine); "honest" ends it
BYZ_ATTACKS = ("inflate", "totals", "rounds", "silent", "replay", "impersonate")
_CTL_FIELDS = {"faults": "faults", "neighbours": "nbrs", "byzantine": "attack"}


class Ctl(_Frame):
    """Ctl v1: ``op = "faults"`` with ``faults``, the fault spec to apply (it replaces the one in
    force), ``op = "neighbours"`` with ``nbrs``, the agent's neighbour list from now on, or
    ``op = "byzantine"`` with ``attack``: the emulated thermostat turns hostile (the Byzantine
    nemesis; ``"honest"`` ends it). Obeyed only as ``[harness] control`` allows."""

    k: Literal["ctl"]
    op: Literal["faults", "neighbours", "byzantine"]
    seq: Annotated[Count, Meta(description="grows strictly; older frames are ignored")]
    faults: Annotated[FaultsTable, Meta(description="op faults: the fault spec (keys of the [faults] TOML table)")] | UnsetType = UNSET
    nbrs: Annotated[Names, Meta(description="op neighbours: the neighbour list (the agent starts a new round)")] | UnsetType = UNSET
    attack: Annotated[Literal[(*BYZ_ATTACKS, "honest")], Meta(  # type: ignore[valid-type]
        description="op byzantine: the attack this agent runs from now on")] | UnsetType = UNSET

    def __post_init__(self) -> None:
        need = _CTL_FIELDS[self.op]
        if getattr(self, need) is UNSET:
            raise invalid("schema", need, f"op {self.op!r} needs {need}")
        for other in _CTL_FIELDS.values():
            if other != need and getattr(self, other) is not UNSET:
                raise invalid("schema", other, f"not allowed with op {self.op!r}")
        if self.nbrs is not UNSET:
            _distinct(self.nbrs, "nbrs")


class GossipBatch(_Frame):
    """Gossip batch v1 (host transport): the gossip frames the agents of one host (a worker
    process sharing one session) sent within one batching window, each as its own gossip v1 frame,
    keyed by its sender so a receiver decodes only the frames its agents listen to."""

    k: Literal["gb"]
    host: Annotated[Name, Meta(description="the sending host; must equal the <host> of the key expression")]
    f: Annotated[list[tuple[Name, Annotated[bytes, Meta(max_length=MAX_GOSSIP_TOTALS_BYTES)]]], Meta(
        min_length=1, max_length=MAX_BATCH_FRAMES,
        description="[sender id, gossip v1 frame] pairs; each frame's src must equal its sender id")]


class Roster(_Frame):
    """Roster v1 (host transport): the agents a host carries now. Put whenever it changes and
    served by the host's queryable; with the host's liveliness token it is the membership of those
    agents for their neighbours (an id leaving the roster, or the token vanishing, is a departure)."""

    k: Literal["roster"]
    host: Annotated[Name, Meta(description="the host; must equal the <host> of the key expression")]
    ids: Annotated[list[Name], Meta(max_length=MAX_ROSTER, description="the agents hosted (distinct)")]
    n: Annotated[Count, Meta(description="grows with every change of the roster; older rosters are ignored")]
    grant: Annotated[bytes, Meta(max_length=MAX_GRANT_BYTES, description=(
        "the host's grant, signed with the fleet key (edge_agent.grants): the ids it may speak for; "
        "receivers that hold the fleet key drop batch entries and roster ids it does not name"))] | UnsetType = UNSET

    def __post_init__(self) -> None:
        _distinct(self.ids, "ids")


def _distinct(names: list[str], where: str) -> None:
    if len(set(names)) != len(names):
        raise invalid("schema", where, "has duplicates")


# ------------------------------------------------------------------ signed command envelope
ALGS = ("hmac-sha256", "ed25519")
ENVELOPE_VERSION = 1
MAX_KID_LEN = 64
MAX_FLEET_AGENTS = 16_384
MAX_SLOTS = MAX_FLEET_AGENTS
MAX_N = 10_000_000
MAX_SPEEDUP = 1e6
MAX_SEQ = (1 << 63) - 1
MAX_CAPACITY_KW = 1e8
MAX_CTL_FRAME_BYTES = MAX_CTL_BYTES
TWO_PI = 2.0 * math.pi


class Envelope(Struct, forbid_unknown_fields=True):
    """The signed envelope: ``sig`` over the raw bytes ``p`` (never over a re-encoding)."""

    v: Literal[1]
    alg: Literal[ALGS]  # type: ignore[valid-type]
    kid: Annotated[str, Meta(max_length=MAX_KID_LEN)]
    p: bytes
    sig: bytes


class CommandBody(Struct, forbid_unknown_fields=True):
    """A coordinator command (kind ``cmd``): the fleet clock, α (eq. (11)), the mode, the slots."""

    epoch: Annotated[float, Meta(ge=0.0, le=1e11, description="fleet clock origin, unix s")]
    speedup: Annotated[float, Meta(gt=0.0, le=MAX_SPEEDUP)]
    alpha: Annotated[float, Meta(ge=0.0, le=TWO_PI, description="phase separation, rad")]
    mode: Mode
    n: Annotated[int, Meta(ge=1, le=MAX_N)]
    # keyed by agent name (the Name rule checked once for all keys below: every agent decodes it)
    slots: Annotated[dict[KeyName, Annotated[int, Meta(ge=0, le=MAX_N)]], Meta(max_length=MAX_SLOTS)]
    # the consensus anchor (PROTOCOL.md §3, "what one neighbour can do"): an agent's law runs
    # within [consensus] anchor_tol of it whatever its neighbours gossip (absent: no anchor)
    fref: Annotated[float, Meta(gt=0.0, le=1000.0, description=(
        "reference frequency, Hz: trimmed mean of the live agents' announced fnat; the agents' "
        "law frequency stays within [consensus] anchor_tol of it"))] | UnsetType = UNSET
    layout: Annotated[int, Meta(ge=1, le=MAX_N, description=(   # coordinator.slots.SlotBook
        "slots the layout spans (≥ n: absent agents' slots held; slots lie in [0, layout), α tiles it); absent: n"))] | UnsetType = UNSET

    def __post_init__(self) -> None:
        span = self.n if self.layout is UNSET else self.layout
        if span < self.n:
            raise invalid("range", "layout", f"{span} must be >= n = {self.n}")
        if len(self.slots) > self.n:
            raise invalid("range", "slots", f"{len(self.slots)} entries, more than n = {self.n}")
        bad = first_bad_name(self.slots)
        if bad is not None:
            raise invalid("schema", "slots (a key)", f"{bad[:80]!r}: {NAME_RULE}")
        if self.slots and max(self.slots.values()) >= span:
            aid, k = next((a, k) for a, k in self.slots.items() if k >= span)
            raise invalid("range", f"slots.{aid}", f"{k} must be in [0, {'n' if self.layout is UNSET else 'layout'} = {span})")


class SignalBody(Struct, forbid_unknown_fields=True):
    """A regulation signal frame (kind ``sig``): ``r`` in [−1, 1], committed ``cap``, ``base`` and
    (optionally) the fleet's ``rated`` power."""

    r: Annotated[float, Meta(ge=-1.0, le=1.0, description="normalised regulation signal")]
    cap: Annotated[float, Meta(gt=0.0, le=MAX_CAPACITY_KW, description="committed capacity, kW")]
    base: Annotated[float, Meta(ge=0.0, le=MAX_CAPACITY_KW, description="baseline, kW")]
    rated: Annotated[float, Meta(ge=0.0, le=MAX_CAPACITY_KW, description=(
        "Σ P of the live agents, kW (with base: the fleet's mean duty, which the gossiped totals must match)"))] | None = None


class CtlBody(Struct, forbid_unknown_fields=True):
    """A harness-signed ctl frame (kind ``ctl``): the bytes of a plain ctl frame."""

    frame: Annotated[bytes, Meta(min_length=1, max_length=MAX_CTL_FRAME_BYTES)]


REQUEST_OPS = ("mode", "alpha", "regulate")
MAX_REQUEST_ENVELOPE_BYTES = 1024
MAX_REPLY_BYTES = 1024


class RequestBody(Struct, forbid_unknown_fields=True):
    """An operator request to the coordinator (kind ``req``, ``tclfleet/<fleet>/coord/request``).

    ``op = "mode"`` sets the fleet's mode (``alpha`` optionally pins α with it; absent: the
    coordinator's own α policy); ``op = "alpha"`` pins α in the mode in force (``alpha = -1``
    hands α back to the coordinator's policy); ``op = "regulate"`` starts (``on = true``) or
    stops regulation (back to ``desync``), refused ``no_regulator`` by a coordinator without one.
    The coordinator signs the real fleet command; agents never see a request."""

    op: Annotated[Literal[REQUEST_OPS], Meta(description="what to change")]  # type: ignore[valid-type]
    mode: Annotated[Mode, Meta(description="op mode: the fleet mode")] | UnsetType = UNSET
    alpha: Annotated[float, Meta(ge=-1.0, le=TWO_PI, description=(
        "op mode / alpha: α to pin, rad; −1 (op alpha): back to the coordinator's policy"))] | UnsetType = UNSET
    on: Annotated[bool, Meta(description="op regulate: start (true) or stop (false)")] | UnsetType = UNSET
    via: Annotated[str, Meta(max_length=128, description="where it came from (e.g. mqtt:<topic>), for the log")] = ""

    def __post_init__(self) -> None:
        need = {"mode": ("mode",), "alpha": ("alpha",), "regulate": ("on",)}[self.op]
        allowed = {"mode": ("mode", "alpha"), "alpha": ("alpha",), "regulate": ("on",)}[self.op]
        for f in need:
            if getattr(self, f) is UNSET:
                raise invalid("schema", f, f"op {self.op!r} needs {f}")
        for f in ("mode", "alpha", "on"):
            if f not in allowed and getattr(self, f) is not UNSET:
                raise invalid("schema", f, f"not allowed with op {self.op!r}")
        if self.op == "mode" and self.alpha is not UNSET and self.alpha < 0:
            raise invalid("range", "alpha", "must be in [0, 2π] with op 'mode'")
        if self.alpha is not UNSET and -1.0 < self.alpha < 0:
            raise invalid("range", "alpha", "−1 (policy) or a phase separation in [0, 2π]")


class Reply(_Frame):
    """The coordinator's answer to a request (plain msgpack, on the query's reply): ``ok`` with the
    request's ``seq``, or a refusal naming its ``reason`` (``req_rejected_<reason>`` is counted)."""

    k: Literal["rep"]
    ok: Annotated[bool, Meta(description="accepted and queued for the next signed command")]
    seq: Annotated[Annotated[int, Meta(ge=-1, le=MAX_SEQ)], Meta(description="the request's seq (−1 if unreadable)")]
    reason: Annotated[str, Meta(max_length=64, description="\"\" when ok, else why it was refused")]
    detail: Annotated[str, Meta(max_length=512, description="a sentence naming the field or the check")]


_Seq = Annotated[int, Meta(ge=0, le=MAX_SEQ)]
_When = Annotated[float, Meta(ge=-1e12, le=1e12)]


class _Payload(Struct, forbid_unknown_fields=True):
    """A signed payload; ``kind`` is a required field (see :class:`_Frame` on tags)."""

    fleet: Annotated[str, Meta(max_length=128, description="the fleet it is for (else wrong_fleet)")]
    seq: Annotated[_Seq, Meta(description="grows strictly, per kind (else replayed)")]
    issued: Annotated[_When, Meta(description="unix s")]
    expires: Annotated[_When, Meta(description="unix s; expires - issued ≤ the verifier's max_ttl")]


class CommandPayload(_Payload):
    kind: Literal["cmd"]
    body: CommandBody


class SignalPayload(_Payload):
    kind: Literal["sig"]
    body: SignalBody


class CtlPayload(_Payload):
    kind: Literal["ctl"]
    body: CtlBody


class RequestPayload(_Payload):
    kind: Literal["req"]
    body: RequestBody


PAYLOADS = {"cmd": CommandPayload, "sig": SignalPayload, "ctl": CtlPayload, "req": RequestPayload}
BODIES = {"cmd": CommandBody, "sig": SignalBody, "ctl": CtlBody, "req": RequestBody}

__all__ = ["VERSION", "Gossip", "Telemetry", "Hello", "Ctl", "Consensus", "Envelope",
           "CommandBody", "SignalBody", "CtlBody", "RequestBody", "Reply", "CommandPayload", "SignalPayload",
           "CtlPayload", "RequestPayload", "PAYLOADS", "BODIES", "MAX_INT", "REQUEST_OPS"]
