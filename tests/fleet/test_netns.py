"""Emulated hosts (:mod:`tclfleet.fleet.netns`) on real network namespaces: reachability, isolation
from the root namespace, every packet fault measured (partition, numgen loss, tbf rate, link
down/up, host kill), clean-up, leftovers, and a Zenoh router inside a host observed from the root
namespace over a unix socket. Needs root (CI runs as root); never skipped."""

from __future__ import annotations

import ipaddress
import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tclfleet.fleet import netns
from tclfleet.fleet.netfaults import TestNet
from tclfleet.fleet.netns import NetnsError

pytestmark = pytest.mark.root

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
BASE = f"{os.getpid() % 100000:05d}"

if os.geteuid() != 0:  # not a skip: CI runs as root and a skipped test there is a failure
    pytest.fail("tests/fleet/test_netns.py needs root (network namespaces, nftables, tc)", pytrace=False)

# One per host: UDP echo on :9000, TCP sink on :9001 (replies with the byte count), and a client
# driven by JSON lines on stdin (udp: send n datagrams, count echoes; tcp: send bytes, time it).
PROBE = textwrap.dedent(r"""
    import json, socket, sys, threading, time
    me = sys.argv[1]
    def udp_echo():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind((me, 9000))
        while True:
            d, a = s.recvfrom(2048); s.sendto(d, a)
    def tcp_sink():
        srv = socket.socket(); srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((me, 9001)); srv.listen(8)
        while True:
            c, _ = srv.accept(); n = 0
            while d := c.recv(65536):
                n += len(d)
            c.sendall(n.to_bytes(8, "big")); c.close()
    def udp(to, n, wait):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind((me, 0)); s.settimeout(0.05)
        got, errs = set(), 0
        def rx():
            end = None
            while end is None or time.monotonic() < end:
                try:
                    got.add(int(s.recv(64)))
                except (socket.timeout, OSError):
                    pass
                if done and end is None:
                    end = time.monotonic() + wait
        done = False
        t = threading.Thread(target=rx); t.start()
        for i in range(n):
            try:
                s.sendto(str(i).encode(), (to, 9000))
            except OSError:
                errs += 1
            if i % 20 == 19:
                time.sleep(0.002)
        done = True; t.join(); s.close()
        return {"sent": n, "got": len(got), "errors": errs}
    def tcp(to, nbytes, timeout):
        t0 = time.monotonic()
        try:
            c = socket.create_connection((to, 9001), timeout=timeout)
            c.sendall(b"x" * nbytes); c.shutdown(socket.SHUT_WR)
            n = int.from_bytes(c.recv(8), "big"); c.close()
            return {"ok": n == nbytes, "elapsed": time.monotonic() - t0}
        except OSError as e:
            return {"ok": False, "error": str(e), "elapsed": time.monotonic() - t0}
    threading.Thread(target=udp_echo, daemon=True).start()
    threading.Thread(target=tcp_sink, daemon=True).start()
    time.sleep(0.1)
    print("ready", flush=True)
    for line in sys.stdin:
        q = json.loads(line)
        r = udp(q["to"], q["n"], q.get("wait", 0.3)) if q["op"] == "udp" else tcp(q["to"], q["bytes"], q.get("timeout", 5))
        print(json.dumps(r), flush=True)
""")


def readline(p: subprocess.Popen, timeout: float) -> str:
    r, _, _ = select.select([p.stdout], [], [], timeout)
    if not r:
        raise AssertionError(f"no line from {p.args} within {timeout} s")
    return p.stdout.readline().strip()


class Probes:
    def __init__(self, net: TestNet):
        self.net = net
        self.p = [net.popen(i, [sys.executable, "-c", PROBE, net.addr(i)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True) for i in range(net.count)]
        for p in self.p:
            assert readline(p, 20) == "ready"

    def ask(self, i: int, q: dict, timeout: float = 30) -> dict:
        self.p[i].stdin.write(json.dumps(q) + "\n")
        self.p[i].stdin.flush()
        return json.loads(readline(self.p[i], timeout))

    def udp(self, src: int, dst: int, n: int = 5, wait: float = 0.3) -> dict:
        return self.ask(src, {"op": "udp", "to": self.net.addr(dst), "n": n, "wait": wait})

    def reach(self, src: int, dst: int) -> bool:
        return self.udp(src, dst, n=3, wait=0.3)["got"] > 0

    def tcp(self, src: int, dst: int, nbytes: int, timeout: float = 5) -> dict:
        return self.ask(src, {"op": "tcp", "to": self.net.addr(dst), "bytes": nbytes, "timeout": timeout})


def root_state() -> tuple:
    links = sorted(x["ifname"] for x in json.loads(subprocess.check_output(["ip", "-j", "link"])))
    addrs = subprocess.check_output(["ip", "-j", "addr"])
    routes = subprocess.check_output(["ip", "-j", "route", "show", "table", "all"])
    return links, addrs, routes


@pytest.fixture(scope="module")
def root_before():
    return root_state()


@pytest.fixture(scope="module")
def net(root_before):
    with TestNet("a" + BASE, 3) as n:
        yield n
    assert not netns.leftovers(f"tf-a{BASE}-")


@pytest.fixture(scope="module")
def probes(net):
    return Probes(net)


@pytest.fixture
def clean_faults(net):
    yield
    net.reset()


def test_layout_and_isolation(net, probes, root_before):
    assert netns.leftovers(f"tf-a{BASE}-") == sorted(net.names())
    assert [net.addr(i) for i in range(3)] == ["10.213.0.1", "10.213.0.2", "10.213.0.3"]
    for i in range(3):
        for j in range(3):
            if i != j:
                assert probes.reach(i, j), (i, j)
    # the root namespace is untouched: same links, addresses, routes; nothing of the subnet in it
    assert root_state() == root_before
    assert "10.213." not in (root_before[1] + root_before[2]).decode()
    for i in range(3):
        routes = json.loads(subprocess.check_output(["ip", "-n", net.ns(i), "-j", "route", "show", "table", "all"]))
        assert not any(r.get("dst") == "default" for r in routes), routes
        p = subprocess.run(["ip", "-n", net.ns(i), "route", "get", "1.1.1.1"], capture_output=True, text=True)
        assert p.returncode != 0 and "unreachable" in p.stderr.lower(), p
        a = json.loads(subprocess.check_output(["ip", "-n", net.ns(i), "-j", "addr"]))
        assert not any(x["family"] == "inet6" for link in a for x in link["addr_info"])   # IPv6 off
    with pytest.raises(NetnsError, match="exist already"):
        TestNet("a" + BASE, 2)


def test_refusals(net):
    with pytest.raises(NetnsError, match="RFC 1918"):
        TestNet("r" + BASE, 2, "192.0.2.0/24")
    with pytest.raises(NetnsError, match="RFC 1918"):
        TestNet("r" + BASE, 2, "8.8.8.0/24")
    # a subnet over any address or route of the root namespace is refused (root's own checked live)
    for link in json.loads(subprocess.check_output(["ip", "-j", "-4", "addr"])):
        for a in link["addr_info"]:
            with pytest.raises(NetnsError):
                netns.check_subnet(f"{a['local']}/{a['prefixlen']}", 2)
    real = netns._root_networks
    try:
        netns._root_networks = lambda: [*real(), ipaddress.ip_network("10.213.0.128/25")]
        with pytest.raises(NetnsError, match="overlaps 10.213.0.128/25"):
            TestNet("r" + BASE, 2)
    finally:
        netns._root_networks = real
    for bad in ("", "UPPER", "a-b", "toolongtag"):
        with pytest.raises(NetnsError, match="tag"):
            TestNet(bad, 2)
    with pytest.raises(NetnsError, match="room"):
        TestNet("r" + BASE, 300)
    with pytest.raises(NetnsError, match="refused"):
        net._cmd("tf-other-h0", "ip", "link")
    with pytest.raises(NetnsError, match="refused"):
        net._cmd(net.ns(0), "sh", "-c", "true")
    with pytest.raises(NetnsError, match="no host"):
        net.addr(3)
    with pytest.raises(NetnsError, match="refused"):
        netns.leftovers("")
    assert not netns.leftovers(f"tf-r{BASE}-")


def test_partition_and_heal(net, probes, clean_faults):
    rec = net.partition([[0], [1, 2]])
    assert {(r["host"], r["chain"]) for r in rec["rules"]} == {(h, c) for h in range(3) for c in ("input", "output")}
    assert all(isinstance(r["handle"], int) for r in rec["rules"])
    assert not probes.reach(0, 1) and not probes.reach(0, 2)
    assert not probes.reach(1, 0) and not probes.reach(2, 0)
    assert probes.reach(1, 2) and probes.reach(2, 1)
    assert probes.udp(0, 0)["got"] == 5                     # a host's own traffic (lo) is never cut
    drops = net.counters(rec)
    assert len(drops) == 6 and sum(d["packets"] for d in drops) > 0
    healed = net.heal(rec)
    assert sorted(healed["deleted"]) == sorted(r["handle"] for r in rec["rules"]) and not healed["missing"]
    assert probes.reach(0, 1) and probes.reach(2, 0)
    assert net.heal(rec)["missing"]                         # already gone: reported, not raised
    # an unlisted host is a group of its own with the other unlisted hosts
    rec = net.partition([[0]])
    assert rec["groups"] == [[0], [1, 2]]
    assert not probes.reach(1, 0) and probes.reach(1, 2)
    net.heal(rec)


def test_loss_rate_measured(net, probes, clean_faults):
    n = 3000
    base = probes.udp(1, 0, n=n)
    assert base["got"] == n, base                           # no loss without the rule
    rec = net.loss(0, 20.0, peer=1, proto="udp")
    r = probes.udp(1, 0, n=n)
    frac = 1 - r["got"] / n
    dropped = sum(c["packets"] for c in net.counters(rec))
    print(f"\nnumgen 20 % loss on UDP: {n - r['got']}/{n} dropped = {frac:.3f} (nft counter {dropped})")
    assert 0.15 <= frac <= 0.25, r
    assert dropped == n - r["got"]
    assert probes.udp(2, 0, n=200)["got"] == 200            # only from the peer
    assert probes.tcp(1, 0, 100_000)["ok"]                  # only udp
    net.unloss(rec)
    # lo: by default a host's own traffic is spared; include_lo drops it too (request and echo)
    rec = net.loss(0, 50.0)
    assert probes.udp(0, 0, n=400)["got"] == 400
    net.unloss(rec)
    rec = net.loss(0, 50.0, include_lo=True)
    got = probes.udp(0, 0, n=400)["got"]
    print(f"50 % loss with include_lo on a host's own echo: {got}/400 back (expect ~25 %)")
    assert got < 200
    net.unloss(rec)


def test_rate_limit_measured(net, probes, clean_faults):
    nbytes = 250_000
    base = probes.tcp(1, 0, nbytes)
    assert base["ok"]
    rec = net.rate(0, 2000)
    assert [q["dev"] for q in rec["qdiscs"]] == ["eth0", "h0"]
    r = probes.tcp(1, 0, nbytes, timeout=20)
    expect = nbytes * 8 / 2_000_000
    print(f"\ntbf 2000 kbit: {nbytes} B in {r['elapsed']:.2f} s (expected {expect:.2f} s; unlimited {base['elapsed']:.3f} s)")
    assert r["ok"] and 0.5 * expect <= r["elapsed"] <= 3 * expect, r
    assert base["elapsed"] < 0.5 * expect
    assert len(net.unrate(0)["cleared"]) == 2
    assert probes.tcp(1, 0, nbytes)["elapsed"] < 0.5 * expect


def test_link_down_up(net, probes, clean_faults):
    rec = net.link_down(2)
    assert rec["cmd"] == f"ip -n {net.ns(2)} link set eth0 down"
    assert not probes.reach(0, 2) and not probes.reach(2, 1)
    net.link_up(2)
    deadline = time.monotonic() + 5
    while not probes.reach(0, 2):
        assert time.monotonic() < deadline, "host 2 not back after link_up"
    assert probes.reach(2, 1)


def test_router_over_unixsock(net, probes):
    """A router inside host 0 (TCP on its address + a unix socket); a client in the root namespace on
    the unix socket sees a put made by a client inside host 1 over TCP to host 0's address."""
    from tclbase.zsession import open_session, zenoh_config

    sock = f"/tmp/tf-a{BASE}-r0.sock"
    if os.path.exists(sock):
        os.unlink(sock)
    tcp = f"tcp/{net.addr(0)}:7447"
    router = net.popen(0, [sys.executable, "-m", "tclfleet.fleet.router", "--listen", tcp,
                           "--listen", f"unixsock-stream/{sock}"], env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        line = readline(router, 30)
        assert line.startswith("ready "), line
        got = []
        s = open_session(lambda: zenoh_config(mode="client", connect=[f"unixsock-stream/{sock}"]))
        try:
            sub = s.declare_subscriber("tf/netns/**", lambda x: got.append(x.payload.to_bytes()))
            time.sleep(0.3)
            put = textwrap.dedent(f"""
                import time
                from tclbase.zsession import zenoh_config
                from tclbase.zsession import open_session
                s = open_session(lambda: zenoh_config(mode="client", connect=["{tcp}"]))
                for i in range(20):
                    s.put("tf/netns/h1", b"from-h1")
                    time.sleep(0.1)
                s.close()
            """)
            t0 = time.monotonic()
            p = net.run(1, [sys.executable, "-c", put], env=ENV, capture_output=True, text=True, timeout=60)
            assert p.returncode == 0, p.stderr
            print(f"\nput from host 1 over TCP seen in the root namespace via unixsock: {len(got)}/20 "
                  f"({time.monotonic() - t0:.1f} s incl. start)")
            assert b"from-h1" in got
            sub.undeclare()
        finally:
            s.close()
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(10)
    assert not os.path.exists(sock)                          # the router removed it on close


def test_host_kill_and_close():
    with TestNet("k" + BASE, 2) as n:
        sleeper = n.popen(1, ["sleep", "100"])
        other = n.popen(0, ["sleep", "100"])
        # `ip netns exec` enters the namespace a moment after the fork: until then the pid is not in it
        deadline = time.monotonic() + 5.0
        while sleeper.pid not in n.pids(1) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sleeper.pid in n.pids(1)
        while other.pid not in n.pids(0) and time.monotonic() < deadline:
            time.sleep(0.02)
        killed = n.host_kill(1)
        assert sleeper.pid in killed and other.pid not in killed
        assert sleeper.wait(5) == -signal.SIGKILL
        assert other.poll() is None
    assert other.wait(5) == -signal.SIGKILL                   # close() killed what host 0 ran
    assert not netns.leftovers(f"tf-k{BASE}-")
    n.close()                                                 # idempotent
    with pytest.raises(NetnsError, match="refused"):
        n.link_down(0)


def test_clean_after_killed_harness():
    tag = "c" + BASE
    code = textwrap.dedent(f"""
        import os, subprocess
        from tclfleet.fleet.netfaults import TestNet
        n = TestNet("{tag}", 2)
        p = subprocess.Popen(n.exec_prefix(1) + ["sleep", "100"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(p.pid, flush=True)
        os._exit(0)                 # no close, no atexit: a killed harness
    """)
    out = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    pid = int(out.stdout)
    names = [f"tf-{tag}-br", f"tf-{tag}-h0", f"tf-{tag}-h1"]
    assert netns.leftovers(f"tf-{tag}-") == names
    assert pid in [int(x) for x in subprocess.check_output(["ip", "netns", "pids", f"tf-{tag}-h1"]).split()]
    assert netns.clean(f"tf-{tag}-") == [names[1], names[2], names[0]]
    assert not netns.leftovers(f"tf-{tag}-")
    assert f"tf-{tag}" not in subprocess.check_output(["ip", "netns", "list"], text=True)
    stat = Path(f"/proc/{pid}/stat")
    assert not stat.exists() or stat.read_text().split(") ")[1].startswith("Z")   # dead (a zombie at most)
