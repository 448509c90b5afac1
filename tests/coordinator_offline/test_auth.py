"""Command envelopes: sign/verify round trip, every rejection reason, fuzzing, key files, CLI."""

from __future__ import annotations

import json
import math
import os
import random
import stat
import subprocess
import sys

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_agent import envelope, fleetkeys, verifier
from edge_agent.envelope import CommandRejected, CommandSigner
from edge_agent.verifier import CommandVerifier

NOW = 1_800_000_000.0


def body(**kw):
    b = {"epoch": NOW - 100.0, "speedup": 10.0, "alpha": 2 * math.pi / 4, "mode": "desync", "n": 4,
         "slots": {"a0": 0, "a1": 1, "a2": 2, "a3": 3}}
    b.update(kw)
    return b


@pytest.fixture(params=["hmac-sha256", "ed25519"])
def key(request):
    return fleetkeys.generate_key(request.param)


def verifier_for(key, **kw):
    ring = key.public_only() if key.alg == "ed25519" else key
    return CommandVerifier(ring, "fleetA", **kw)


def reason(v, raw, now=NOW):
    with pytest.raises(CommandRejected) as ei:
        v.verify(raw, now)
    return ei.value.reason


def resign(key, payload):
    p = msgpack.packb(payload, use_bin_type=True)
    return msgpack.packb({"v": 1, "alg": key.alg, "kid": key.kid, "p": p, "sig": key.sign(p)}, use_bin_type=True)


def test_round_trip_both_algorithms(key):
    s = CommandSigner(key, key.kid, "fleetA")
    v = verifier_for(key)
    raw = s.sign(body(), ttl=30.0, now=NOW)
    out = v.verify(raw, NOW + 1)
    assert out["body"] == body()
    assert out["fleet"] == "fleetA" and out["kind"] == "cmd"
    assert out["expires"] == pytest.approx(NOW + 30.0)
    assert v.counters["accepted"] == 1 and v.last_seq == out["seq"]


def test_seq_monotonic_and_replay_rejected(key):
    s = CommandSigner(key, key.kid, "fleetA")
    v = verifier_for(key)
    raws = [s.sign(body(alpha=0.1 * i), ttl=30.0, now=NOW) for i in range(50)]
    seqs = [msgpack.unpackb(msgpack.unpackb(r)["p"])["seq"] for r in raws]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    v.verify(raws[10], NOW)
    assert reason(v, raws[10]) == "replayed"      # same message again
    assert reason(v, raws[3]) == "replayed"       # older one
    v.verify(raws[11], NOW)                       # newer ones still accepted
    assert v.counters["replayed"] == 2 and v.counters["accepted"] == 2


def test_seq_survives_restart_even_with_clock_going_back(tmp_path, monkeypatch):
    key = fleetkeys.generate_key()
    f = tmp_path / "seq"
    s1 = CommandSigner(key, key.kid, "fleetA", seq_file=f)
    last = [s1.sign(body(), 10.0, now=NOW) for _ in range(3)][-1]
    last_seq = msgpack.unpackb(msgpack.unpackb(last)["p"])["seq"]
    assert int(f.read_text()) == last_seq
    # wall clock jumps back one hour: a fresh signer must still exceed the persisted seq
    real = envelope.time.time_ns
    monkeypatch.setattr(envelope.time, "time_ns", lambda: real() - 3600 * 10**9)
    s2 = CommandSigner(key, key.kid, "fleetA", seq_file=f)
    seq2 = msgpack.unpackb(msgpack.unpackb(s2.sign(body(), 10.0, now=NOW))["p"])["seq"]
    assert seq2 == last_seq + 1
    assert stat.S_IMODE(os.stat(f).st_mode) == 0o600


def test_verifier_state_file_rejects_replay_after_agent_restart(tmp_path):
    key = fleetkeys.generate_key()
    s = CommandSigner(key, key.kid, "fleetA")
    raw = s.sign(body(), 30.0, now=NOW)
    CommandVerifier(key, "fleetA", state_file=tmp_path / "st").verify(raw, NOW)
    v2 = CommandVerifier(key, "fleetA", state_file=tmp_path / "st")
    assert reason(v2, raw) == "replayed"


def test_time_window(key):
    s = CommandSigner(key, key.kid, "fleetA")
    v = verifier_for(key, max_skew=2.0)
    assert reason(v, s.sign(body(), 5.0, now=NOW), now=NOW + 5.001) == "expired"
    assert reason(v, s.sign(body(), 5.0, now=NOW + 2.5)) == "future"
    v.verify(s.sign(body(), 5.0, now=NOW + 1.9), NOW)  # within skew: accepted
    assert v.counters == {**{r: 0 for r in envelope.REASONS}, "accepted": 1, "expired": 1, "future": 1}


def test_shared_auth_cache_keeps_time_and_replay_per_verifier(key):
    """Verifiers sharing an AuthCache authenticate an envelope once; each still judges expiry and
    replays itself, altered bytes are checked in full, and a cache of another keyring is refused."""
    s = CommandSigner(key, key.kid, "fleetA")
    v1, v2 = verifier_for(key), verifier_for(key)
    cache = verifier.AuthCache(v1.profile)
    v1.use_cache(cache)
    v2.use_cache(cache)
    raw = s.sign(body(), ttl=10.0, now=NOW)
    assert v1.verify(raw, NOW)["body"] == body()
    assert v2.verify(raw, NOW)["body"] == body()
    assert (cache.misses, cache.hits) == (1, 1)
    assert reason(v1, raw) == "replayed" and reason(v2, raw) == "replayed"
    v3 = verifier_for(key, cache=cache)
    assert reason(v3, raw, now=NOW + 10.5) == "expired"        # a cached envelope, its own clock
    tampered = bytearray(raw)
    tampered[-1] ^= 1
    assert reason(v3, bytes(tampered)) == "bad_signature"       # different bytes: full check
    assert reason(v3, bytes(tampered)) == "bad_signature"       # cached rejection, same reason
    assert v3.counters["bad_signature"] == 2
    other = CommandVerifier(fleetkeys.generate_key("hmac-sha256"), "fleetA")
    with pytest.raises(ValueError, match="another keyring"):
        other.use_cache(cache)
    with pytest.raises(ValueError, match="another keyring"):
        CommandVerifier(v1.keyring, "fleetB", cache=cache)


def test_signature_and_key_failures(key):
    s = CommandSigner(key, key.kid, "fleetA")
    v = verifier_for(key)
    raw = s.sign(body(), 30.0, now=NOW)
    env = msgpack.unpackb(raw)
    # flip one bit of the payload: signature must fail
    p = bytearray(env["p"])
    p[len(p) // 2] ^= 0x01
    assert reason(v, msgpack.packb({**env, "p": bytes(p)})) == "bad_signature"
    sig = bytearray(env["sig"])
    sig[0] ^= 0x80
    assert reason(v, msgpack.packb({**env, "sig": bytes(sig)})) == "bad_signature"
    assert reason(v, msgpack.packb({**env, "kid": "nobody"})) == "unknown_key"
    other = fleetkeys.generate_key(key.alg, kid=key.kid)  # same kid, different key material
    assert reason(v, CommandSigner(other, key.kid, "fleetA").sign(body(), 30.0, now=NOW)) == "bad_signature"
    wrong_alg = "ed25519" if key.alg == "hmac-sha256" else "hmac-sha256"
    assert reason(v, msgpack.packb({**env, "alg": wrong_alg})) == "bad_signature"
    assert reason(v, msgpack.packb({k: x for k, x in env.items() if k != "sig"})) == "unsigned"
    assert reason(v, msgpack.packb({**env, "sig": b""})) == "unsigned"
    payload = msgpack.unpackb(env["p"])
    assert reason(v, msgpack.packb(payload)) == "unsigned"  # a bare payload without envelope
    v.verify(raw, NOW)  # the untouched one still verifies


def test_non_finite_clock_is_a_caller_error():
    key = fleetkeys.generate_key()
    v = CommandVerifier(key, "fleetA")
    raw = CommandSigner(key, key.kid, "fleetA").sign(body(), 30.0, now=NOW)
    for bad in (float("nan"), float("inf"), None):
        with pytest.raises(ValueError, match="finite"):
            v.verify(raw, bad)
    assert v.counters["accepted"] == 0
    v.verify(raw, NOW)


def test_public_key_cannot_sign():
    key = fleetkeys.generate_key("ed25519")
    with pytest.raises(ValueError, match="public-only"):
        CommandSigner(key.public_only(), key.kid, "f")


def test_wrong_fleet_and_ranges():
    key = fleetkeys.generate_key()
    v = CommandVerifier(key, "fleetA")
    assert reason(v, CommandSigner(key, key.kid, "fleetB").sign(body(), 30.0, now=NOW)) == "wrong_fleet"
    good = msgpack.unpackb(msgpack.unpackb(CommandSigner(key, key.kid, "fleetA").sign(body(), 30.0, now=NOW))["p"])
    cases = {
        "out_of_range": [dict(alpha=-0.001), dict(alpha=2 * math.pi + 1e-9), dict(alpha=float("nan")),
                         dict(alpha=float("inf")), dict(speedup=0.0), dict(speedup=-1.0), dict(n=0),
                         dict(epoch=float("nan")), dict(mode="party"), dict(slots={"a": 4}),
                         dict(slots={"a": -1}), dict(n=1, slots={"a": 0, "b": 0})],
        "malformed": [dict(alpha="1.0"), dict(alpha=True), dict(n=4.0), dict(n=True), dict(slots=[1, 2]),
                      dict(slots={"a": 1.0}), dict(mode=3), dict(epoch=None),
                      dict(slots={"": 0}), dict(slots={"x" * 200: 0}), dict(slots={"a/b": 0})],   # not names
    }
    seq = good["seq"]
    for want, mods in cases.items():
        for m in mods:
            seq += 1
            bad = {**good, "seq": seq, "body": {**good["body"], **m}}
            assert reason(v, resign(key, bad)) == want, m
    seq += 1
    for bad in [{**good, "seq": seq, "expires": good["issued"] - 1},
                {**good, "seq": seq, "expires": good["issued"] + 10 * 24 * 3600},
                {**good, "seq": -5}, {**good, "seq": seq, "issued": float("nan")}]:
        assert reason(v, resign(key, bad)) == "out_of_range", bad
    for bad in [{**good, "kind": "telemetry"}, {**good, "seq": 1.5}, {**good, "extra": 1},
                {k: x for k, x in good.items() if k != "body"}, {**good, "body": {**good["body"], "x": 1}},
                {**good, "fleet": 7}]:
        assert reason(v, resign(key, bad)) == "malformed", bad
    assert v.counters["accepted"] == 0


def test_signer_refuses_invalid_body():
    key = fleetkeys.generate_key()
    s = CommandSigner(key, key.kid, "fleetA")
    with pytest.raises(ValueError, match="alpha"):
        s.sign(body(alpha=7.0), 30.0)
    with pytest.raises(ValueError, match="ttl"):
        s.sign(body(), float("nan"))


def test_size_limit():
    key = fleetkeys.generate_key()
    v = CommandVerifier(key, "fleetA", max_bytes=1000)
    raw = CommandSigner(key, key.kid, "fleetA").sign(body(n=200, slots={f"agent-{i}": i for i in range(200)}),
                                                     30.0, now=NOW)
    assert len(raw) > 1000
    assert reason(v, raw) == "malformed"


def _mutations(raw: bytes, rng: random.Random):
    b = bytearray(raw)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(4)
        if op == 0 and b:
            b[rng.randrange(len(b))] = rng.randrange(256)
        elif op == 1 and b:
            del b[rng.randrange(len(b)):][: rng.randint(1, 8)]
        elif op == 2:
            i = rng.randrange(len(b) + 1)
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        else:
            b = b[: rng.randrange(len(b) + 1)]
    return bytes(b)


def test_seeded_fuzz_never_raises_anything_else(key):
    s = CommandSigner(key, key.kid, "fleetA")
    v = verifier_for(key)
    rng = random.Random(1234)
    base = [s.sign(body(alpha=0.01 * i), 30.0, now=NOW) for i in range(20)]
    accepted = 0
    for _ in range(3000):
        raw = _mutations(rng.choice(base), rng)
        try:
            v.verify(raw, NOW)
            accepted += 1
        except CommandRejected as e:
            assert e.reason in envelope.REASONS
    assert sum(v.counters.values()) == 3000
    assert v.counters["malformed"] > 0 and v.counters["bad_signature"] > 0
    # a mutated envelope is accepted only if the signed payload survived intact (e.g. a changed
    # map order is still a valid encoding); it can never carry a different, unsigned body
    assert accepted <= 20


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_hypothesis_arbitrary_bytes(raw):
    key = fleetkeys.generate_key()
    v = CommandVerifier(key, "fleetA")
    with pytest.raises(CommandRejected) as ei:
        v.verify(raw, NOW)
    assert ei.value.reason in envelope.REASONS


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True),
                  st.text(max_size=10), st.binary(max_size=10))
_objs = st.recursive(_leaf, lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=6), c,
                                                                                         max_size=6)),
                     max_leaves=20)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(["v", "alg", "kid", "p", "sig", "x"]), _objs, max_size=6), _objs)
def test_hypothesis_structured_envelopes(env, payload):
    """Well-formed msgpack of the wrong shape, and validly signed payloads of arbitrary shape."""
    key = fleetkeys.generate_key()
    v = CommandVerifier(key, "fleetA")
    for raw in (msgpack.packb(env, use_bin_type=True), resign(key, payload)):
        with pytest.raises(CommandRejected) as ei:
            v.verify(raw, NOW)
        assert ei.value.reason in envelope.REASONS


def test_key_files_and_errors(tmp_path):
    for alg in fleetkeys.ALGS:
        k = fleetkeys.generate_key(alg)
        paths = fleetkeys.save_key(k, tmp_path / f"{alg}.key")
        assert stat.S_IMODE(os.stat(paths[0]).st_mode) == 0o600
        assert fleetkeys.load_key(paths[0]) == k
        with pytest.raises(FileExistsError):
            fleetkeys.save_key(fleetkeys.generate_key(alg), tmp_path / f"{alg}.key")
        assert fleetkeys.load_key(paths[0]) == k  # untouched
        if alg == "ed25519":
            pub = fleetkeys.load_key(paths[1])
            assert not pub.can_sign and pub.public == k.public_bytes()
    bad = tmp_path / "bad.key"
    for text, field in [("nonsense", "invalid JSON"), ("[]", "JSON object"),
                        (json.dumps({"tclfleet_key": 1, "alg": "rsa", "kid": "k"}), "'alg'"),
                        (json.dumps({"tclfleet_key": 1, "alg": "hmac-sha256", "kid": "k", "secret": "@@"}),
                         "'secret'"),
                        (json.dumps({"tclfleet_key": 1, "alg": "hmac-sha256", "kid": "k"}), "'secret'")]:
        bad.write_text(text)
        with pytest.raises(fleetkeys.KeyFileError, match=field) as ei:
            fleetkeys.load_key(bad)
        assert str(bad) in str(ei.value)


def run_cli(*args, cwd):
    code = "import sys; from tclfleet.cli import main; sys.exit(main())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, "PYTHONPATH": os.getcwd()})


def test_cli_keys(tmp_path):
    r = run_cli("keys", "new", "--out", "fleet.key", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(os.stat(tmp_path / "fleet.key").st_mode) == 0o600
    before = (tmp_path / "fleet.key").read_bytes()
    r = run_cli("keys", "new", "--out", "fleet.key", cwd=tmp_path)
    assert r.returncode == 2 and "exists" in r.stderr
    assert (tmp_path / "fleet.key").read_bytes() == before
    r = run_cli("keys", "new", "--out", "fleet.key", "--ed25519", "--overwrite", "--kid", "coord-1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_cli("keys", "show", "fleet.key.pub", "--json", cwd=tmp_path)
    info = json.loads(r.stdout)
    assert info["alg"] == "ed25519" and info["kid"] == "coord-1" and info["can_sign"] is False
    assert "private" not in r.stdout and "secret" not in r.stdout
    (tmp_path / "junk.key").write_text("{}")
    r = run_cli("keys", "show", "junk.key", cwd=tmp_path)
    assert r.returncode == 2 and "junk.key" in r.stderr
