"""Emulated hosts for the fleet harness: network namespaces joined by a bridge. The packet faults on
them are :mod:`tclfleet.fleet.netfaults` (whose :class:`~tclfleet.fleet.netfaults.TestNet` is the
class to use).

:class:`HostNamespaces` ``(tag, count, subnet)`` creates, for a run tagged ``tag``::

    tf-<tag>-br                 a namespace holding only the bridge ``br0`` and one veth ``h<i>`` per host
    tf-<tag>-h0 … h<count-1>    one namespace per host: ``lo`` up, ``eth0`` (the veth's peer) with
                                address ``subnet + i + 1``, no default route, IPv6 off, and an
                                nftables table ``inet tclfleet`` (chains ``input``/``output`` at the
                                filter hooks, policy accept) for the faults

Everything is created with ``ip -n <ns> …`` (each veth is created inside the bridge namespace with its
peer placed straight into the host namespace), so nothing ever appears in the root namespace, even for
an instant. The subnet must be RFC 1918 and must not overlap any address or route of the root
namespace (``ip -j addr`` / ``ip -j route show table all``): the addresses exist only inside the
namespaces, and with no default route there no packet can leave them. IPv6 is switched off in every
namespace, so there are no link-local addresses that the IPv4 nftables rules would not see.

Safety: every command goes through :meth:`HostNamespaces._cmd`, which runs ``ip``/``tc`` with ``-n NS`` or
``nft``/``sysctl`` under ``ip netns exec NS``, never without a namespace, and refuses any namespace
this :class:`HostNamespaces` did not create. ``ip netns add/del/pids`` only ever take ``tf-`` names.

Lifetime: :meth:`HostNamespaces.close` (also the context manager's exit and an :mod:`atexit` hook) SIGKILLs
every process in each namespace (``ip netns pids``), waits for them to go, then ``ip netns del`` each;
it is idempotent and carries on past errors, so a second call finishes what an interrupted first
left. Leftovers of a killed harness are found by name: :func:`leftovers` / :func:`clean`
(``tclfleet fleet clean``).


Observing the fleet from the root namespace (measured, ``test_router_over_unixsock``): a Zenoh router
started inside host 0 with ``--listen tcp/<addr0>:7447 --listen unixsock-stream//tmp/<x>.sock`` is
reachable from a client session in the *root* namespace through the unix socket (the filesystem is
shared; unix sockets are not bound to a network namespace), and a put from a client inside host 1
over TCP to host 0's address reaches the root-namespace subscriber. So the harness observes without
any address, route or rule on the root's interfaces. Zenoh removes the socket file when the router
closes; a SIGKILLed router leaves it behind, and a new router on the same path simply replaces it
(measured), so a path must be unique to its run: a second router would take over a live one's path.
Measured: 20 of 20 puts from host 1 arrived, 2.2 s from starting the putting process.
"""

from __future__ import annotations

import atexit
import ipaddress
import json
import os
import re
import signal
import subprocess
import threading
import time
from typing import Any

PREFIX = "tf-"
TABLE = "inet tclfleet"
_TAG_RE = re.compile(r"^[a-z0-9]{1,8}$")
_NS_RE = re.compile(r"^tf-[a-z0-9]{1,8}-(br|h[0-9]{1,3})$")
_PREFIX_RE = re.compile(r"^tf-[a-z0-9-]*$")
_RFC1918 = [ipaddress.ip_network(n) for n in ("10.0.0.0/8", "172.16.0.0/12", "192.168.0.0/16")]


class NetnsError(RuntimeError):
    """A namespace command failed (the command and its stderr in the message), or was refused."""


def _sh(argv: list[str], input: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(argv, input=input, capture_output=True, text=True)
    if check and p.returncode != 0:
        raise NetnsError(f"{' '.join(argv)}: exit {p.returncode}: {(p.stderr or p.stdout).strip()}")
    return p


def _netns_op(op: str, name: str) -> subprocess.CompletedProcess:
    """``ip netns add|del|pids NAME``, for ``tf-`` names only."""
    if op not in ("add", "del", "pids") or not _NS_RE.match(name):
        raise NetnsError(f"refused: ip netns {op} {name!r} (only tf-<tag>-br|h<i> names)")
    return _sh(["ip", "netns", op, name])


def _exists(name: str) -> bool:
    return os.path.exists(f"/run/netns/{name}")


def _ns_pids(name: str) -> list[int]:
    p = _sh(["ip", "netns", "pids", name], check=False)
    return [int(x) for x in p.stdout.split() if x.isdigit()] if p.returncode == 0 else []


def _kill_ns(name: str, sig: int = signal.SIGKILL, wait_s: float = 5.0) -> list[int]:
    """Signal every process in namespace ``name``; with SIGKILL, repeat until none is left (a
    process may fork while it is being killed). Returns the pids signalled."""
    me = os.getpid()
    done: list[int] = []
    end = time.monotonic() + wait_s
    while True:
        pids = [p for p in _ns_pids(name) if p != me]
        new = [p for p in pids if p not in done]
        for p in new:
            try:
                os.kill(p, sig)
            except ProcessLookupError:
                pass
        done += new
        if sig != signal.SIGKILL or not pids or time.monotonic() > end:
            return done
        time.sleep(0.02)


def leftovers(prefix: str = PREFIX) -> list[str]:
    """Namespaces named ``prefix*`` (default: every tclfleet namespace, ``tf-*``)."""
    if not _PREFIX_RE.match(prefix):
        raise NetnsError(f"refused: prefix {prefix!r} must start with 'tf-'")
    try:
        names = os.listdir("/run/netns")
    except FileNotFoundError:
        return []
    return sorted(n for n in names if n.startswith(prefix) and _NS_RE.match(n))


def clean(prefix: str = PREFIX) -> list[str]:
    """Kill every process in, and delete, every namespace named ``prefix*`` (hosts before bridges).
    Returns the names removed. For ``tclfleet fleet clean`` after a killed harness."""
    names = sorted(leftovers(prefix), key=lambda n: (n.endswith("-br"), n))
    removed = []
    for n in names:
        _kill_ns(n)
        if _exists(n):
            _netns_op("del", n)
        removed.append(n)
    return removed


def _root_networks() -> list[ipaddress.IPv4Network]:
    """Every IPv4 address (as its network) and route destination of the root namespace."""
    nets: list[ipaddress.IPv4Network] = []
    for link in json.loads(_sh(["ip", "-j", "-4", "addr"]).stdout or "[]"):
        for a in link.get("addr_info", []):
            if a.get("family") == "inet":
                nets.append(ipaddress.ip_network(f"{a['local']}/{a['prefixlen']}", strict=False))
    for r in json.loads(_sh(["ip", "-j", "-4", "route", "show", "table", "all"]).stdout or "[]"):
        dst = r.get("dst", "")
        if dst and dst != "default":
            nets.append(ipaddress.ip_network(dst, strict=False))
    return nets


def check_subnet(subnet: str, count: int) -> ipaddress.IPv4Network:
    """``subnet`` as a network, if it is RFC 1918, holds ``count`` hosts and overlaps nothing of the
    root namespace; else :class:`NetnsError`."""
    try:
        net = ipaddress.ip_network(subnet)
    except ValueError as e:
        raise NetnsError(f"subnet {subnet!r}: {e}") from None
    if not isinstance(net, ipaddress.IPv4Network) or not any(net.subnet_of(p) for p in _RFC1918):
        raise NetnsError(f"subnet {subnet}: not inside a private RFC 1918 range")
    if count < 1 or count > net.num_addresses - 2:
        raise NetnsError(f"subnet {subnet}: room for {net.num_addresses - 2} hosts, {count} asked")
    for n in _root_networks():
        if n.overlaps(net):
            raise NetnsError(f"subnet {subnet} overlaps {n} of the root namespace")
    return net


class HostNamespaces:
    """``count`` emulated hosts in namespaces ``tf-<tag>-h<i>``, bridged in ``tf-<tag>-br``.

    Hosts are numbered 0…count-1; host ``i`` has address :meth:`addr` ``(i)`` on ``eth0``. Start a
    process inside host ``i`` with :meth:`exec_prefix` ``(i) + argv`` (or :meth:`run`/:meth:`popen`)."""

    def __init__(self, tag: str, count: int, subnet: str = "10.213.0.0/24"):
        if not _TAG_RE.match(tag or ""):
            raise NetnsError(f"tag {tag!r}: 1-8 characters [a-z0-9]")
        self.tag = tag
        self.count = count
        self.net = check_subnet(subnet, count)
        self.bridge_ns = f"{PREFIX}{tag}-br"
        self.host_ns = [f"{PREFIX}{tag}-h{i}" for i in range(count)]
        if old := leftovers(f"{PREFIX}{tag}-"):
            raise NetnsError(f"namespaces of tag {tag!r} exist already: {old} (tclfleet fleet clean)")
        self._mine: set[str] = set()
        self._lock = threading.RLock()
        self.closed = False
        atexit.register(self.close)
        try:
            self._create()
        except BaseException:
            self.close()
            raise

    # ---- naming -------------------------------------------------------------------------------
    def ns(self, i: int) -> str:
        if not (isinstance(i, int) and 0 <= i < self.count):
            raise NetnsError(f"no host {i!r} (0..{self.count - 1})")
        return self.host_ns[i]

    def addr(self, i: int) -> str:
        self.ns(i)
        return str(self.net.network_address + i + 1)

    def names(self) -> list[str]:
        """Every namespace of this net, hosts then bridge."""
        return [*self.host_ns, self.bridge_ns]

    def exec_prefix(self, i: int) -> list[str]:
        return ["ip", "netns", "exec", self._guard(self.ns(i))]

    def run(self, i: int, argv: list[str], **kw: Any) -> subprocess.CompletedProcess:
        """``subprocess.run`` of ``argv`` inside host ``i``."""
        return subprocess.run(self.exec_prefix(i) + list(argv), **kw)

    def popen(self, i: int, argv: list[str], **kw: Any) -> subprocess.Popen:
        """``subprocess.Popen`` of ``argv`` inside host ``i`` (``ip netns exec`` execs it: same pid)."""
        return subprocess.Popen(self.exec_prefix(i) + list(argv), **kw)

    def pids(self, i: int) -> list[int]:
        return _ns_pids(self._guard(self.ns(i)))

    def host_kill(self, host: int, sig: int = signal.SIGKILL) -> list[int]:
        """Send ``sig`` to every process of ``host`` (with SIGKILL: until none is left)."""
        return _kill_ns(self._guard(self.ns(host)), sig)


    # ---- the one command helper ---------------------------------------------------------------
    def _guard(self, ns: str) -> str:
        if self.closed or ns not in self._mine:
            raise NetnsError(f"refused: namespace {ns!r} is not one this net ({self.tag}) holds")
        return ns

    def _cmd(self, ns: str, tool: str, *args: str, input: str | None = None,
             check: bool = True) -> subprocess.CompletedProcess:
        """Run ``tool`` (ip, tc, nft, sysctl) inside namespace ``ns``, never outside one."""
        self._guard(ns)
        if tool in ("ip", "tc"):
            argv = [tool, "-n", ns, *args]
        elif tool in ("nft", "sysctl"):
            argv = ["ip", "netns", "exec", ns, tool, *args]
        else:
            raise NetnsError(f"refused: tool {tool!r}")
        return _sh(argv, input=input, check=check)

    # ---- creation / removal -------------------------------------------------------------------
    def _create(self) -> None:
        for n in [self.bridge_ns, *self.host_ns]:
            _netns_op("add", n)
            self._mine.add(n)
            self._cmd(n, "sysctl", "-q", "-w", "net.ipv6.conf.all.disable_ipv6=1",
                      "net.ipv6.conf.default.disable_ipv6=1")
            self._cmd(n, "ip", "link", "set", "lo", "up")
        br = self.bridge_ns
        self._cmd(br, "ip", "link", "add", "br0", "type", "bridge")
        self._cmd(br, "ip", "link", "set", "br0", "up")
        chains = "".join(f"add chain {TABLE} {c} {{ type filter hook {c} priority 0; policy accept; }}\n"
                         for c in ("input", "output"))
        for i, h in enumerate(self.host_ns):
            self._cmd(br, "ip", "link", "add", f"h{i}", "type", "veth", "peer", "name", "eth0", "netns", h)
            self._cmd(br, "ip", "link", "set", f"h{i}", "master", "br0")
            self._cmd(br, "ip", "link", "set", f"h{i}", "up")
            self._cmd(h, "ip", "addr", "add", f"{self.addr(i)}/{self.net.prefixlen}", "dev", "eth0")
            self._cmd(h, "ip", "link", "set", "eth0", "up")
            self._cmd(h, "nft", "-f", "-", input=f"add table {TABLE}\n{chains}")

    def close(self) -> None:
        """Kill every process in each namespace, then delete it. Idempotent; carries on past errors
        and raises the first one at the end (a second call finishes the job)."""
        with self._lock:
            if self.closed:
                return
            first: BaseException | None = None
            for n in [*self.host_ns, self.bridge_ns]:
                try:
                    if _exists(n):
                        _kill_ns(n)
                        _netns_op("del", n)
                    self._mine.discard(n)
                except Exception as e:  # keep removing the others
                    first = first or e
            if first is not None:
                raise first
            self.closed = True
            atexit.unregister(self.close)

    def __enter__(self) -> HostNamespaces:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
