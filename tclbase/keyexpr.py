"""Key-expression scheme of a tclfleet fleet on Zenoh — the one place it is defined.

All keys live under ``tclfleet/<fleet>/``; ``<fleet>`` and ``<id>`` are *names*: 1–64 characters
from ``[A-Za-z0-9_.-]`` (no ``/``, ``*``, ``$``, ``?``, ``#``), so a name can never widen a key
expression into a wildcard.

===============================================  ==============  ==========================================
key expression                                   kind (wire.py)  who puts / who listens
===============================================  ==============  ==========================================
``tclfleet/<fleet>/agent/<id>/gossip``           gossip          agent ``<id>`` → its neighbours
``tclfleet/<fleet>/telemetry/<id>``              telemetry       agent ``<id>`` → coordinator, harness
``tclfleet/<fleet>/agent/<id>/ctl``              ctl             harness → agent ``<id>`` (faults, neighbours)
``tclfleet/<fleet>/ctl``                         ctl             harness → every agent of the fleet
``tclfleet/<fleet>/hello/<id>``                  hello           agent ``<id>`` on start → coordinator
``tclfleet/<fleet>/cmd/state``                   signed command  coordinator → every agent (edge_agent.envelope)
``tclfleet/<fleet>/cmd/current``                 signed command  queryable of the coordinator; a joining
                                                                 agent ``get``s the command in force
``tclfleet/<fleet>/alive/<id>``                  liveliness      token of agent ``<id>`` (membership)
``tclfleet/<fleet>/coord/request``               signed request  queryable of the coordinator: operator
                                                                 requests (kind ``req``) → a ``rep`` reply
``tclfleet/<fleet>/host/<host>/gossip``          gossip batch    host transport: a worker's agents' gossip
``tclfleet/<fleet>/host/<host>/roster``          roster          host transport: the agents it carries
``tclfleet/<fleet>/host/<host>/alive``           liveliness      host transport: the worker's token
===============================================  ==============  ==========================================

The three ``host/`` keys belong to the host transport of shared-session workers
(:mod:`edge_agent.host_transport`): ``<host>`` is a worker's name, under the same rules as ``<id>``.

Telemetry has a subtree of its own (``telemetry/<id>``, not ``agent/<id>/telemetry``): only the
wildcard ``telemetry/*`` listens to it, so the router holds no resource for a telemetry key and
routes each put anew against the resources that key could match. Beside the per-agent gossip and
ctl keys of ``agent/`` that took ~1.3 ms of router CPU a put with 5,000 gossip subscribers
(zenoh 1.10); in its own subtree, 63 µs (``benchmarks/bench_zenoh_routes.py``, docs/benchmarks.md).
"""

from __future__ import annotations

from tclbase.schema.types import NAME_RE, check_name  # noqa: F401  (check_name: the name rule, said once, for key builders' callers)

ROOT = "tclfleet"

def _fleet_key(fleet: str, *path: str) -> str:
    """``tclfleet/<fleet>/<path...>``: every key of the fleet."""
    return "/".join((ROOT, fleet, *path))


def _agent_key(fleet: str, agent: str, leaf: str) -> str:
    """``tclfleet/<fleet>/agent/<id>/<leaf>``: the keys each agent puts (``agent = "*"``: all agents')."""
    return _fleet_key(fleet, "agent", agent, leaf)


def gossip(fleet: str, agent: str) -> str:
    return _agent_key(fleet, agent, "gossip")


def telemetry(fleet: str, agent: str) -> str:
    """``tclfleet/<fleet>/telemetry/<id>``: a subtree of its own, apart from the per-agent keys."""
    return _fleet_key(fleet, "telemetry", agent)


def telemetry_all(fleet: str) -> str:
    return _fleet_key(fleet, "telemetry", "*")


def agent_ctl(fleet: str, agent: str) -> str:
    return _agent_key(fleet, agent, "ctl")


def fleet_ctl(fleet: str) -> str:
    return _fleet_key(fleet, "ctl")


def hello(fleet: str, agent: str) -> str:
    return _fleet_key(fleet, "hello", agent)


def cmd_state(fleet: str) -> str:
    return _fleet_key(fleet, "cmd", "state")


def cmd_signal(fleet: str) -> str:
    """Signed regulation signal frames (r, capacity, baseline), published by the coordinator."""
    return _fleet_key(fleet, "cmd", "signal")


def cmd_current(fleet: str) -> str:
    return _fleet_key(fleet, "cmd", "current")


def coord_request(fleet: str) -> str:
    """Operator requests to the coordinator (signed, kind ``req``): a queryable it serves."""
    return _fleet_key(fleet, "coord", "request")


def alive(fleet: str, agent: str) -> str:
    return _fleet_key(fleet, "alive", agent)


def alive_all(fleet: str) -> str:
    return _fleet_key(fleet, "alive", "*")


# ---- host transport (shared-session workers): keys per host, not per agent
def host_gossip(fleet: str, host: str) -> str:
    """``tclfleet/<fleet>/host/<host>/gossip``: gossip batches of the agents ``<host>`` carries."""
    return _fleet_key(fleet, "host", host, "gossip")


def host_roster(fleet: str, host: str) -> str:
    """``tclfleet/<fleet>/host/<host>/roster``: the host's roster, put on change and served by its
    queryable."""
    return _fleet_key(fleet, "host", host, "roster")


def host_alive(fleet: str, host: str) -> str:
    """``tclfleet/<fleet>/host/<host>/alive``: the host's liveliness token."""
    return _fleet_key(fleet, "host", host, "alive")


def host_of(key: str, fleet: str, leaf: str) -> str | None:
    """``<host>`` from ``tclfleet/<fleet>/host/<host>/<leaf>``, else None."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[1] != fleet or parts[2] != "host" or parts[4] != leaf:
        return None
    return parts[3] if NAME_RE.match(parts[3]) else None


# the subtrees whose keys end in an agent's id: tclfleet/<fleet>/<subtree>/<id>
SUBTREES = ("alive", "telemetry", "hello")


def agent_of(key: str, fleet: str, leaf: str) -> str | None:
    """``<id>`` from ``tclfleet/<fleet>/<leaf>/<id>`` for a leaf of :data:`SUBTREES`, or from
    ``tclfleet/<fleet>/agent/<id>/<leaf>`` (``gossip``, ``ctl``); else None. Every reader of an id
    in a key goes through here, so a change of layout is made once."""
    parts = key.split("/")
    if leaf in SUBTREES:
        ok = len(parts) == 4 and parts[2] == leaf
    else:
        ok = len(parts) == 5 and parts[2] == "agent" and parts[4] == leaf
    if not ok or parts[0] != ROOT or parts[1] != fleet:
        return None
    return parts[3] if NAME_RE.match(parts[3]) else None
