"""A secured fleet on loopback: a bundle (CA, certificates, passwords, ACL), an install into a
temporary root, and a real Zenoh router subprocess (``tclfleet deploy router``) on a free port."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers.zenoh_net import free_port

from tclfleet.deploy import zconf
from tclfleet.deploy.install import Bundle, init_bundle, install
from tclfleet.fleet.procs import wait_until as wait_for  # noqa: F401

FLEET = "sec"
HONEST = [f"h{i}" for i in range(6)]      # hosted by worker w1 (Byzantine tests)
AGENTS = ["a0", "a1", "a2", "x"]         # x: an authenticated agent turned attacker
HOSTED = {"hw": ["hw0", "hw1", "hw2"], "hv": ["hv0", "hv1", "hv2"]}   # workers on the host transport


def start_router(config: Path, timeout: float = 20.0) -> subprocess.Popen:
    """``tclfleet deploy router --zenoh-config FILE`` in a subprocess; returns once it printed ``ready``."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    p = subprocess.Popen([sys.executable, "-m", "tclfleet.cli", "deploy", "router", "--zenoh-config", str(config)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r, _, _ = select.select([p.stdout], [], [], 0.2)
        if r:
            line = p.stdout.readline()
            if line.startswith("ready"):
                return p
            if not line and p.poll() is not None:
                break
    err = p.stderr.read() if p.poll() is not None else ""
    stop(p)
    raise RuntimeError(f"router did not start: {err[-2000:]}")


def stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def exec_start(unit: Path, env_file: Path, **override: str) -> list[str]:
    """ExecStart of an installed unit with its env file expanded as systemd does (``${X}`` in a
    word, ``$X`` split into words); ``override`` replaces env values."""
    import re
    import shlex

    env = {}
    for line in env_file.read_text().splitlines():
        k, _, v = line.partition("=")
        env[k] = shlex.split(v)[0] if shlex.split(v) else ""
    env.update(override)
    line = next(x for x in unit.read_text().splitlines() if x.startswith("ExecStart="))[len("ExecStart="):]
    out: list[str] = []
    for w in line.split():
        m = re.fullmatch(r"\$(\w+)", w)
        if m:
            out += env[m.group(1)].split()
        else:
            out.append(re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], w))
    return out


def roster(port: int, mtls: bool = True) -> zconf.Roster:
    ps = [zconf.Principal("agent", a) for a in AGENTS]
    ps += [zconf.Principal("worker", "w1", agents=list(HONEST)), zconf.Principal("coordinator", "coordinator"),
           zconf.Principal("bridge", "uno", agents=[f"uno{i}" for i in range(4)]),
           zconf.Principal("harness", "harness"), zconf.Principal("gateway", "ha")]
    ps += [zconf.Principal("worker", h, agents=ids, transport="host") for h, ids in HOSTED.items()]
    return zconf.Roster(fleet=FLEET, mtls=mtls, routers=[zconf.RouterSpec("hub", "127.0.0.1", port,
                                                                          listen=f"tls/127.0.0.1:{port}")],
                        principals=ps)


class SecureFleet:
    """Installed bundle + running router; ``config(user)`` is the installed client config path."""

    def __init__(self, tmp: Path, mtls: bool = True) -> None:
        self.port = free_port()
        self.bundle_dir = tmp / "bundle"
        init_bundle(self.bundle_dir, roster(self.port, mtls))
        self.bundle = Bundle.load(self.bundle_dir)
        self.root = tmp / "root"
        from edge_agent.fleetkeys import generate_key, save_key

        self.cmd_key = generate_key("ed25519", kid="fleet-cmd")
        save_key(self.cmd_key, tmp / "command.key")
        install(self.bundle, "router", "hub", root=self.root)
        for a in AGENTS:
            install(self.bundle, "agent", a, root=self.root, command_key=tmp / "command.key")
        install(self.bundle, "worker", "w1", root=self.root, command_key=tmp / "command.key")
        for h in HOSTED:
            install(self.bundle, "worker", h, root=self.root, command_key=tmp / "command.key")
        install(self.bundle, "bridge", "uno", root=self.root, command_key=tmp / "command.key")
        install(self.bundle, "coordinator", FLEET, root=self.root, command_key=tmp / "command.key")
        self.etc = self.root / "etc/tclfleet"
        self.router_proc = start_router(self.etc / "zenoh/router-hub.json5")
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.pub_key = self.etc / "keys/command.key.pub"

    def config(self, user: str) -> Path:
        return self.etc / "zenoh" / f"{user}.json5"

    def zconfig(self, user: str, **over):
        """The installed config as tclfleet loads it (``tclbase.zsession.zenoh_config``), with a
        shorter connect timeout and optional JSON5 overrides ``{"a/b": value or None}``."""
        from tclbase.zsession import zenoh_config

        if user in ("harness", "gateway-ha"):
            path = self.harness_config(user)
        else:
            path = self.config(user)
        if over:
            text = path.read_text()
            body = json.loads(text[text.index("{"):])
            for k, v in over.items():
                d = body
                *head, last = k.split("/")
                for h in head:
                    d = d.setdefault(h, {})
                if v is None:
                    d.pop(last, None)
                else:
                    d[last] = v
            path = path.with_name(f".test-{user}-{abs(hash(json.dumps(over, sort_keys=True)))}.json5")
            path.write_text(json.dumps(body))
            os.chmod(path, 0o600)
        c = zenoh_config(path)
        c.insert_json5("connect/timeout_ms", "2000")
        return c

    def harness_config(self, user: str = "harness") -> Path:
        """The client config of a principal ``install`` has no unit for (the harness, a gateway)."""
        from tclfleet.deploy.zconf import Paths, client_config, dumps

        p = self.etc / "zenoh" / f"{user}.json5"
        if not p.exists():
            import shutil

            for ext in ("pem", "key"):
                shutil.copy2(self.bundle_dir / "certs" / f"client-{user}.{ext}", self.etc / "certs")
            p.write_text(dumps(client_config(self.bundle.roster, user, self.bundle.passwords[user],
                                             Paths(str(self.etc))), user))
            os.chmod(p, 0o600)
        return p

    def open(self, user: str, **over):
        import zenoh

        return zenoh.open(self.zconfig(user, **over))

    def close(self) -> None:
        stop(self.router_proc)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    f = SecureFleet(tmp_path_factory.mktemp("secure"))
    yield f
    f.close()


class Units:
    """The systemd units installed under ``root``, started as systemd would (their ExecStart with the
    instance's env file expanded, :func:`exec_start`); every process started is ended on exit."""

    def __init__(self, root: Path) -> None:
        self.etc, self.units = root / "etc/tclfleet", root / "etc/systemd/system"
        self.env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
        self.procs: list[subprocess.Popen] = []

    def command(self, role: str, name: str) -> list[str]:
        return exec_start(self.units / f"tclfleet-{role}@.service", self.etc / f"{role}-{name}.env")

    def start(self, role: str, name: str, *extra: str) -> subprocess.Popen:
        """Start instance ``name`` of ``role`` (``extra``: flags after the unit's own); a router is
        returned once it printed ``ready``."""
        p = subprocess.Popen([*self.command(role, name), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=self.env)
        self.procs.append(p)
        if role == "router":
            assert p.stdout.readline().startswith("ready"), p.stderr.read() if p.poll() is not None else ""
        return p

    def __enter__(self) -> Units:
        return self

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            stop(p)
