"""Real packet faults on emulated hosts (:mod:`tclfleet.fleet.netns`): nftables rules in each host's
table ``inet tclfleet``, ``tc tbf`` rate limits and links set down. :class:`TestNet` is the
emulated hosts with these faults.

Faults (each returns a JSON-able record of what was really installed, for the history)::

    partition(groups)         -> {"op": "net_partition", "rules": [{host, ns, chain, handle, rule}, …]}
    heal(record)                 deletes exactly those rule handles; counters(record): their drops
    loss(host, percent, peer=None, proto=None, include_lo=False)
                              -> {"op": "net_loss", "rules": […]};  unloss(record)
    rate(host, kbit, …)       -> {"op": "net_rate", "qdiscs": [{ns, dev, cmd}, …]};  unrate(host)
    link_down(host) / link_up(host) -> {"op": "link_down"|"link_up", ns, dev, cmd}
    host_kill(host, sig)      -> [pids signalled]
    reset()                      every rule flushed, every tbf removed, every link up

``partition``: in every host, input drops ``ip saddr`` of the hosts in other groups and output drops
``ip daddr`` of them (two rules per host, both directions cut at both ends). Hosts in no group form
one more group together. Loopback traffic inside a host is never touched (it carries only the host's
own addresses).

``loss``: ``numgen random mod 10000 < round(percent*100) drop`` on the host's *input* chain (so
0.01 % resolution), optionally only from one ``peer`` host's address and only ``udp``/``tcp``.
Traffic between processes of one host — an agent and its own host's router, even when addressed to
the host's ``eth0`` address — goes over ``lo`` inside that namespace and also passes the input hook;
by default the rule carries ``iifname "eth0"`` so it only hits traffic from other hosts;
``include_lo=True`` drops it on ``lo`` as well. TCP losses are retransmitted (delay, not loss).
Measured (``tests/fleet/test_netns.py``, 4 runs): 20 % on UDP over 3,000 datagrams dropped 19.7,
20.2, 20.7, 21.0 %, each time exactly the rule's nft counter. With ``include_lo`` a host's echo to
itself passes the input hook twice (request and reply on ``lo``): 50 % loss let 24–27 % through.

``rate``: ``tc qdisc replace dev … root tbf rate <kbit>kbit burst <B> latency <ms>ms`` on the host's
``eth0`` (its egress) and, with ``direction="both"`` (the default), on its bridge-side veth ``h<i>``
in the bridge namespace (its ingress). There is no ``netem`` on this machine: delay/jitter are not
offered. Measured: at 2,000 kbit/s, 250 kB over TCP took 1.03 s (expected 1.00 s; 1 ms unlimited).

``link_down``/``link_up``: ``ip -n HOST link set eth0 down|up``; the kernel drops the subnet route
while the link is down and puts it back when it comes up (the address stays).
"""

from __future__ import annotations

import json
import re

from .netns import TABLE, HostNamespaces, NetnsError

_HANDLE_RE = re.compile(r"# handle (\d+)\s*$", re.M)


class TestNet(HostNamespaces):
    """Emulated hosts (:class:`~tclfleet.fleet.netns.HostNamespaces`) with packet faults; each fault
    returns a JSON-able record of what was really installed, for the history."""

    __test__ = False       # not a pytest class

    def _add_rule(self, host: int, chain: str, rule: str) -> dict:
        out = self._cmd(self.ns(host), "nft", "--echo", "--handle", "add", "rule", *TABLE.split(), chain, rule).stdout
        m = _HANDLE_RE.search(out)
        if not m:
            raise NetnsError(f"nft gave no handle for {rule!r}: {out!r}")
        return {"host": host, "ns": self.ns(host), "chain": chain, "handle": int(m.group(1)), "rule": rule}

    def _del_rules(self, record: dict) -> dict:
        deleted, missing = [], []
        for r in record.get("rules", []):
            p = self._cmd(self.ns(r["host"]), "nft", "delete", "rule", *TABLE.split(), r["chain"],
                          "handle", str(r["handle"]), check=False)
            (deleted if p.returncode == 0 else missing).append(r["handle"])
        return {"op": record.get("op", "") + "_heal", "deleted": deleted, "missing": missing}

    def partition(self, groups: list[list[int]], action: str = "drop") -> dict:
        """Cut the hosts of each group from those of every other group (hosts in no group form one
        more group). ``action``: ``"drop"`` (silently: connections time out, leases expire) or
        ``"reject"`` (TCP answered with a reset, the rest with ICMP admin-prohibited: links close at
        once). Record: every rule installed, with its host, chain and nft handle."""
        if action not in ("drop", "reject"):
            raise NetnsError(f"partition action must be 'drop' or 'reject', got {action!r}")
        seen: dict[int, int] = {}
        for g, members in enumerate(groups):
            for h in members:
                self.ns(h)
                if h in seen:
                    raise NetnsError(f"host {h} in two groups of {groups}")
                seen[h] = g
        rest = [h for h in range(self.count) if h not in seen]
        for h in rest:
            seen[h] = len(groups)
        rules = []
        for h in range(self.count):
            others = [self.addr(o) for o in range(self.count) if seen[o] != seen[h]]
            if not others:
                continue
            s = "{ " + ", ".join(others) + " }"
            if action == "drop":
                for chain, match in (("input", f"ip saddr {s}"), ("output", f"ip daddr {s}")):
                    rules.append(self._add_rule(h, chain, f"{match} counter drop comment \"tf partition\""))
            else:
                # Refused where it arrives, so that the refusal reaches the sender: its resets and
                # ICMP errors pass; every other packet from the far side is answered with a TCP
                # reset or ICMP admin-prohibited. (An output rule would turn the sender's own
                # packets into soft errors: its TCP links would linger until their lease expires.)
                m = f"ip saddr {s}"
                for rule in (f"{m} tcp flags rst accept comment \"tf partition\"",
                             f"{m} meta l4proto icmp accept comment \"tf partition\"",
                             f"{m} meta l4proto tcp counter reject with tcp reset comment \"tf partition\"",
                             f"{m} counter reject with icmpx type admin-prohibited comment \"tf partition\""):
                    rules.append(self._add_rule(h, "input", rule))
        return {"op": "net_partition", "action": action,
                "groups": [list(g) for g in groups] + ([rest] if rest and groups else []), "rules": rules}

    def heal(self, record: dict) -> dict:
        """Delete exactly the rules of ``record`` (partition or loss). Returns the handles deleted and
        those already gone (``missing``)."""
        return self._del_rules(record)

    unloss = heal

    def counters(self, record: dict) -> list[dict]:
        """What ``record``'s rules have dropped so far: one ``{host, chain, handle, packets, bytes}``
        per rule still installed (nft counters; for the history: the drops really done)."""
        out = []
        for r in record.get("rules", []):
            js = json.loads(self._cmd(self.ns(r["host"]), "nft", "-j", "-a", "list", "chain",
                                      *TABLE.split(), r["chain"]).stdout)
            for item in js.get("nftables", []):
                rule = item.get("rule")
                if rule and rule.get("handle") == r["handle"]:
                    for e in rule.get("expr", []):
                        if "counter" in e:
                            out.append({"host": r["host"], "chain": r["chain"], "handle": r["handle"],
                                        **e["counter"]})
        return out

    def loss(self, host: int, percent: float, peer: int | None = None, proto: str | None = None,
             include_lo: bool = False) -> dict:
        """Drop ``percent`` % of the packets arriving at ``host`` at random (nft ``numgen random``):
        only from ``peer``'s address if given, only ``proto`` (udp/tcp) if given; from other hosts
        only (``iifname "eth0"``) unless ``include_lo``, which also drops the host's own lo traffic."""
        if not 0 <= percent <= 100:
            raise NetnsError(f"loss {percent!r} %: not in 0..100")
        if proto not in (None, "udp", "tcp"):
            raise NetnsError(f"loss proto {proto!r}: udp, tcp or None")
        parts = []
        if not include_lo:
            parts.append('iifname "eth0"')
        if peer is not None:
            parts.append(f"ip saddr {self.addr(peer)}")
        if proto:
            parts.append(f"meta l4proto {proto}")
        parts.append(f"numgen random mod 10000 < {round(percent * 100)} counter drop comment \"tf loss\"")
        rule = self._add_rule(host, "input", " ".join(parts))
        return {"op": "net_loss", "host": host, "percent": percent, "peer": peer, "proto": proto,
                "include_lo": include_lo, "rules": [rule]}

    # ---- tc / ip link faults ------------------------------------------------------------------
    def _rate_devs(self, host: int, direction: str) -> list[tuple[str, str]]:
        if direction not in ("out", "in", "both"):
            raise NetnsError(f"rate direction {direction!r}: out, in or both")
        devs = []
        if direction in ("out", "both"):
            devs.append((self.ns(host), "eth0"))
        if direction in ("in", "both"):
            devs.append((self.bridge_ns, f"h{host}"))
        return devs

    def rate(self, host: int, kbit: float, direction: str = "both", burst_bytes: int | None = None,
             latency_ms: float = 50.0) -> dict:
        """Limit ``host``'s bandwidth to ``kbit`` kbit/s with ``tc tbf``: its egress (``out``, on its
        ``eth0``), its ingress (``in``, on its veth in the bridge namespace) or ``both``."""
        if kbit <= 0:
            raise NetnsError(f"rate {kbit!r} kbit: must be > 0")
        burst = burst_bytes or max(4096, int(kbit * 1000 / 8 / 50))   # 20 ms worth, ≥ a few MTUs
        qdiscs = []
        for ns, dev in self._rate_devs(host, direction):
            args = ["qdisc", "replace", "dev", dev, "root", "tbf", "rate", f"{kbit:g}kbit",
                    "burst", str(burst), "latency", f"{latency_ms:g}ms"]
            self._cmd(ns, "tc", *args)
            qdiscs.append({"ns": ns, "dev": dev, "cmd": "tc -n " + ns + " " + " ".join(args)})
        return {"op": "net_rate", "host": host, "kbit": kbit, "direction": direction, "qdiscs": qdiscs}

    def unrate(self, host: int) -> dict:
        """Remove the tbf (if any) from both of ``host``'s devices. Returns the devices cleared."""
        cleared = []
        for ns, dev in self._rate_devs(host, "both"):
            q = json.loads(self._cmd(ns, "tc", "-j", "qdisc", "show", "dev", dev).stdout or "[]")
            if any(x.get("kind") == "tbf" and x.get("root") for x in q):
                self._cmd(ns, "tc", "qdisc", "del", "dev", dev, "root")
                cleared.append({"ns": ns, "dev": dev})
        return {"op": "net_unrate", "host": host, "cleared": cleared}

    def _link(self, host: int, state: str) -> dict:
        args = ["link", "set", "eth0", state]
        self._cmd(self.ns(host), "ip", *args)
        return {"op": f"link_{state}", "host": host, "ns": self.ns(host), "dev": "eth0",
                "cmd": f"ip -n {self.ns(host)} " + " ".join(args)}

    def link_down(self, host: int) -> dict:
        return self._link(host, "down")

    def link_up(self, host: int) -> dict:
        return self._link(host, "up")

    def reset(self) -> dict:
        """Every host back to normal: rules flushed, tbf removed, eth0 up."""
        for h in range(self.count):
            for c in ("input", "output"):
                self._cmd(self.ns(h), "nft", "flush", "chain", *TABLE.split(), c)
            self.unrate(h)
            self.link_up(h)
        return {"op": "net_reset", "hosts": list(range(self.count))}
