"""Issue 12, authentication side: bounded work before trust, whole-name matching, keys in files
(Ed25519 by default, exposed secret keys refused), and Zenoh's message size cap on a real link."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest
from agent_helpers import wait_for
from helpers.zenoh_net import client_factory

from edge_agent import envelope, fleetkeys, verifier, wire
from edge_agent.config import agent_config, load_toml
from edge_agent.envelope import CommandRejected, CommandSigner
from edge_agent.fleetkeys import FleetKey
from edge_agent.verifier import CommandVerifier
from tclbase import keyexpr
from tclbase.errors import ConfigError
from tclbase.zsession import ZENOH_MAX_MESSAGE_BYTES, zenoh_config

REPO = Path(__file__).resolve().parents[2]
NOW = 1_800_000_000.0
HKEY = FleetKey(alg="hmac-sha256", kid="k1", secret=b"s" * 32)


def cli(*args, cwd=None, timeout=60):
    return subprocess.run([sys.executable, "-m", "tclfleet.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO)})


def reject(v: CommandVerifier, raw: bytes) -> CommandRejected:
    with pytest.raises(CommandRejected) as e:
        v.verify(raw, NOW)
    return e.value


def body(n: int):
    return {"epoch": NOW - 100.0, "speedup": 10.0, "alpha": 2 * math.pi / n, "mode": "desync", "n": n,
            "slots": {f"agent-{i:08d}-{'x' * 40}": i for i in range(n)}}


# ------------------------------------------------------------------------- bounded before trusted

def test_envelope_size_follows_the_fleet_size():
    """A command of 30,000 slots (~2 MiB, within the old 8 MiB limit) is refused before any decoding;
    one of the largest fleet the agents accept still passes; a signal frame's limit is 1 KiB."""
    with pytest.raises(ValueError):      # the signer refuses to emit what agents would refuse
        CommandSigner(HKEY, None, "f").sign(body(30_000), 60.0, now=NOW)
    p = msgpack.packb({"kind": "cmd", "fleet": "f", "seq": 1, "issued": NOW, "expires": NOW + 60,
                       "body": body(30_000)})
    big = msgpack.packb({"v": 1, "alg": "hmac-sha256", "kid": "k1", "p": p, "sig": HKEY.sign(p)})
    assert envelope.MAX_ENVELOPE_BYTES < len(big) < 8 << 20
    e = reject(CommandVerifier(HKEY, "f"), big)
    assert e.reason == "malformed" and "exceeds" in e.detail
    ok = CommandSigner(HKEY, None, "f").sign(body(envelope.MAX_FLEET_AGENTS), 60.0, now=NOW)
    assert len(ok) <= envelope.MAX_ENVELOPE_BYTES
    assert CommandVerifier(HKEY, "f").verify(ok, NOW)["body"]["n"] == envelope.MAX_FLEET_AGENTS
    assert CommandVerifier(HKEY, "f", kind="sig").max_bytes == envelope.MAX_SIG_ENVELOPE_BYTES
    e = reject(CommandVerifier(HKEY, "f", kind="sig"), b"\x00" * 2000)
    assert e.reason == "malformed" and "exceeds" in e.detail


def test_envelope_structure_is_bounded_before_the_signature():
    """Strings, arrays and maps in an unauthenticated envelope are refused by its declaration
    (tclbase.schema.frames.Envelope), naming the field, before any signature work."""
    v = CommandVerifier(HKEY, "f")
    env = msgpack.unpackb(CommandSigner(HKEY, None, "f").sign(body(4), 60.0, now=NOW))
    for bad, field in (({**env, "kid": "k" * 100_000}, "kid"),                       # a long string
                       ({**env, "x": list(range(100_000))}, "x: unknown key"),       # an array
                       ({**env, "alg": {str(i): i for i in range(10_000)}}, "alg")):  # a big map
        e = reject(v, msgpack.packb(bad))
        assert e.reason == "malformed" and f"envelope: {field}" in e.detail, e


def test_payload_is_decoded_with_limits_even_when_signed():
    """Even a correctly signed payload is decoded with limits (a leaked key buys no unbounded work)."""
    p = msgpack.packb({"kind": "cmd", "fleet": "f", "seq": 1, "issued": NOW, "expires": NOW + 10,
                       "body": {"junk": list(range(50_000))}})
    raw = msgpack.packb({"v": 1, "alg": "hmac-sha256", "kid": "k1", "p": p, "sig": HKEY.sign(p)})
    e = reject(CommandVerifier(HKEY, "f"), raw)
    assert e.reason == "malformed" and "payload.body.junk: unknown key" in e.detail, e


def test_auth_cache_is_bounded_in_bytes():
    v = CommandVerifier(HKEY, "f")
    cache = verifier.AuthCache(v.profile)
    v.use_cache(cache)
    for _ in range(20):   # 20 distinct forgeries of 1 MiB each: 16 entries would pin 16 MiB
        raw = msgpack.packb({"v": 1, "alg": "hmac-sha256", "kid": "k1", "p": os.urandom(1 << 20),
                             "sig": b"\x01" * 32})
        assert reject(v, raw).reason == "bad_signature"
        assert cache.bytes <= cache.max_bytes
    assert cache.max_bytes <= 8 << 20 and cache.evicted > 0
    ok = CommandSigner(HKEY, None, "f").sign(body(envelope.MAX_FLEET_AGENTS), 60.0, now=NOW)
    v.verify(ok, NOW)                     # the largest legitimate command still fits the budget
    assert cache.get(ok) is not None and cache.bytes <= cache.max_bytes


# -------------------------------------------------------------------------------------- names

@pytest.mark.parametrize("name", ["a1\n", "a1\r\n", "a1 ", "\u0430" + "1", "a\uff11", "\uff41" + "1",
                                  "a\u0661", "\u212a", "a1\x00", ""])
def test_names_are_matched_whole_and_ascii_only(name):
    with pytest.raises(ValueError):
        keyexpr.check_name(name)
    assert keyexpr.agent_of(f"tclfleet/f/alive/{name}", "f", "alive") is None
    assert keyexpr.agent_of(f"tclfleet/f/telemetry/{name}", "f", "telemetry") is None
    assert keyexpr.agent_of(f"tclfleet/f/agent/{name}/gossip", "f", "gossip") is None
    with pytest.raises(wire.Drop):
        wire.decode_hello(wire.encode_hello(name, NOW, 0.003, 0.45, 1.66, [], "1"))
    with pytest.raises(ConfigError):
        agent_config({"agent": {"id": name}})


def test_plain_names_still_pass():
    for name in ("a1", "A-b_c.9", "x" * 64):
        assert keyexpr.check_name(name) == name
    assert keyexpr.agent_of("tclfleet/f/alive/a1", "f", "alive") == "a1"
    assert keyexpr.agent_of(keyexpr.telemetry("f", "a1"), "f", "telemetry") == "a1"
    assert keyexpr.agent_of(keyexpr.gossip("f", "a1"), "f", "gossip") == "a1"
    assert keyexpr.agent_of(keyexpr.hello("f", "a1"), "f", "hello") == "a1"
    # another fleet, another subtree, a leaf of another kind, or one level too deep: no agent
    for key, leaf in (("tclfleet/g/telemetry/a1", "telemetry"), ("tclfleet/f/alive/a1", "telemetry"),
                      ("tclfleet/f/agent/a1/telemetry", "telemetry"), ("tclfleet/f/telemetry/a1/x", "telemetry"),
                      ("tclfleet/f/agent/a1/ctl", "gossip"), ("tclfleet/f/telemetry/a1", "alive")):
        assert keyexpr.agent_of(key, "f", leaf) is None, (key, leaf)


# --------------------------------------------------------------------------------------- keys

def test_keys_new_defaults_to_ed25519_and_agents_get_the_pub(tmp_path):
    r = cli("keys", "new", "--out", "fleet.key", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "alg=ed25519" in r.stdout
    assert fleetkeys.load_key(tmp_path / "fleet.key").alg == "ed25519"
    pub = fleetkeys.load_key(tmp_path / "fleet.key.pub")
    assert not pub.can_sign
    r = cli("keys", "new", "--out", "h.key", "--hmac", cwd=tmp_path)
    assert r.returncode == 0 and fleetkeys.load_key(tmp_path / "h.key").alg == "hmac-sha256"
    assert not (tmp_path / "h.key.pub").exists()


def test_exposed_secret_key_files_are_refused(tmp_path):
    fleetkeys.save_key(fleetkeys.generate_key(kid="k"), tmp_path / "k.key")
    fleetkeys.save_key(fleetkeys.generate_key("hmac-sha256", kid="h"), tmp_path / "h.key")
    assert fleetkeys.load_key(tmp_path / "k.key").can_sign          # 0600: fine
    os.chmod(tmp_path / "k.key.pub", 0o644)
    assert not fleetkeys.load_key(tmp_path / "k.key.pub").can_sign  # a public key may be world-readable
    # (0640 for the service's own group is fine: tests/deployment/test_key_files.py)
    for name, mode in (("k.key", 0o660), ("h.key", 0o604), ("h.key", 0o620)):
        os.chmod(tmp_path / name, mode)
        with pytest.raises(fleetkeys.KeyFileError, match="group or others") as e:
            fleetkeys.load_key(tmp_path / name)
        assert str(tmp_path / name) in str(e.value)
        with pytest.raises(fleetkeys.KeyFileError):          # wherever it is loaded: signer, verifier
            CommandSigner(tmp_path / name, None, "f")
    r = cli("keys", "show", "h.key", cwd=tmp_path)
    assert r.returncode == 2 and "h.key" in r.stderr and "group or others" in r.stderr
    # the agent refuses to start on it (exit 2, the file named) instead of ignoring every command
    r = cli("agent", "--id", "x", "--command-key", str(tmp_path / "h.key"), "--connect", "tcp/127.0.0.1:9",
            "--duration", "1", cwd=tmp_path)
    assert r.returncode == 2 and str(tmp_path / "h.key") in r.stderr and "group or others" in r.stderr
    # and so does the coordinator
    r = cli("coordinator", "--fleet", "f", "--command-key", str(tmp_path / "h.key"), "--connect", "tcp/127.0.0.1:9",
            "--duration", "1", cwd=tmp_path)
    assert r.returncode == 2 and "h.key" in r.stderr


def test_key_hex_in_toml_is_a_migration_error(tmp_path):
    (tmp_path / "a.toml").write_text('[agent]\nid = "a1"\n[command]\nkey_hex = "' + "00" * 32 + '"\n')
    with pytest.raises(ConfigError, match="key_hex") as e:
        load_toml(tmp_path / "a.toml")
    assert "key_file" in str(e.value) and "keys new" in str(e.value)
    with pytest.raises(ConfigError, match="key_hex"):
        agent_config({"agent": {"id": "a1"}, "command": {"key_hex": "00" * 32}})
    r = cli("agent", "-c", str(tmp_path / "a.toml"), "--duration", "1", cwd=tmp_path)
    assert r.returncode == 2 and "key_hex" in r.stderr


# ---------------------------------------------------------------------------- Zenoh message cap

def _json5_files():
    return sorted((REPO / "deploy/zenoh").rglob("*.json5"))


@pytest.mark.parametrize("path", _json5_files(), ids=lambda p: p.name)
def test_every_shipped_zenoh_config_caps_the_message_size(path):
    import json

    import zenoh

    c = zenoh.Config.from_file(str(path))
    assert json.loads(c.get_json("transport/link/rx/max_message_size")) <= ZENOH_MAX_MESSAGE_BYTES


def test_zenoh_config_caps_messages_on_a_real_link(fresh_router):
    """Zenoh drops a 3 MiB message at the receiving end of a link; 1 MiB still passes."""
    import json

    import zenoh

    from tclbase.zsession import open_session

    assert json.loads(zenoh_config().get_json("transport/link/rx/max_message_size")) == ZENOH_MAX_MESSAGE_BYTES
    ep = fresh_router
    a = open_session(client_factory(ep))
    b = open_session(client_factory(ep))
    got: list[int] = []
    try:
        sub = b.declare_subscriber("cap/test", zenoh.handlers.Callback(lambda s: got.append(len(s.payload.to_bytes())),
                                                                      indirect=False))
        time.sleep(0.5)
        pub = a.declare_publisher("cap/test", congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(b"x" * (3 << 20))
        pub.put(b"y" * (1 << 20))
        assert wait_for(lambda: (1 << 20) in got, 10)
        time.sleep(0.5)
        assert got == [1 << 20]
        sub.undeclare()
    finally:
        a.close()
        b.close()
