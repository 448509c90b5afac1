"""``tclfleet deploy certs``: CA, router certificate with SAN, client certificates; 0600 keys."""

from __future__ import annotations

import ipaddress
import stat

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tclfleet.cli import main
from tclfleet.deploy.certs import CertError, make_certs


def mode(p) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def load(p) -> x509.Certificate:
    return x509.load_pem_x509_certificate(p.read_bytes())


def test_make_certs(tmp_path):
    out = tmp_path / "c"
    made = make_certs(out, {"hub": ["hub.example", "10.0.0.1"]}, ["agent-a0", "coordinator"])
    assert set(made) == {"ca", "router-hub", "client-agent-a0", "client-coordinator"}
    for w in made.values():
        assert mode(w.key) == 0o600 and mode(w.cert) == 0o644
    assert not list(out.glob(".*tmp*")), "atomic writes leave no temporaries"
    ca = load(made["ca"].cert)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    r = load(made["router-hub"].cert)
    r.verify_directly_issued_by(ca)
    san = r.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "hub.example"}
    assert set(san.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address("127.0.0.1"),
                                                             ipaddress.ip_address("10.0.0.1")}
    assert not r.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    c = load(made["client-agent-a0"].cert)
    c.verify_directly_issued_by(ca)
    assert c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "agent-a0"
    assert list(c.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value) == [ExtendedKeyUsageOID.CLIENT_AUTH]


def test_ca_reused_and_no_clobber(tmp_path):
    out = tmp_path / "c"
    make_certs(out, {"hub": []}, [])
    ca1 = (out / "ca.pem").read_bytes()
    make_certs(out, {"site": []}, ["agent-a1"])            # more certificates under the same CA
    assert (out / "ca.pem").read_bytes() == ca1
    load(out / "client-agent-a1.pem").verify_directly_issued_by(load(out / "ca.pem"))
    with pytest.raises(FileExistsError):
        make_certs(out, {"hub": []}, [])
    make_certs(out, {"hub": []}, [], overwrite=True)


@pytest.mark.parametrize("routers, clients", [({"hub": ["bad host!"]}, []), ({"../x": []}, []), ({}, ["a/b"]),
                                              ({}, ["a", "a"])])
def test_invalid_requests(tmp_path, routers, clients):
    with pytest.raises(CertError):
        make_certs(tmp_path / "c", routers, clients)


def test_cli(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["deploy", "certs", "--out", str(out), "--hosts", "hub.lan,192.168.1.2", "--client", "agent-a0"]) == 0
    assert (out / "router-router.pem").exists() and mode(out / "client-agent-a0.key") == 0o600
    assert main(["deploy", "certs", "--out", str(out), "--hosts", "hub.lan"]) == 2      # exists, no --force
    assert main(["deploy", "certs", "--out", str(tmp_path / "d"), "--hosts", "no spaces"]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.skipif(__import__("shutil").which("openssl") is None, reason="openssl not installed")
def test_documented_openssl_steps_interoperate(tmp_path):
    """Certificates from deploy/certs-openssl.sh (the documented openssl steps) in place of the
    bundle's: a real router and two mTLS clients exchange a sample through the ACL."""
    import subprocess
    import time
    from pathlib import Path

    import zenoh
    from helpers.zenoh_net import free_port

    from edge_agent.fleetkeys import generate_key, save_key
    from tclbase import keyexpr
    from tclbase.zsession import zenoh_config
    from tclfleet.deploy import zconf
    from tclfleet.deploy.install import Bundle, init_bundle, install

    from .conftest import start_router, stop, wait_for

    port = free_port()
    ro = zconf.Roster(fleet="o", routers=[zconf.RouterSpec("hub", "127.0.0.1", port, listen=f"tls/127.0.0.1:{port}")],
                      principals=[zconf.Principal("agent", "a0"), zconf.Principal("agent", "a1")])
    init_bundle(tmp_path / "b", ro)
    certs = tmp_path / "b/certs"
    for p in certs.iterdir():
        p.unlink()
    script = Path(__file__).resolve().parents[2] / "deploy/certs-openssl.sh"
    r = subprocess.run(["sh", str(script), str(certs), "hub", "DNS:hub.lan", "agent-a0", "agent-a1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert mode(certs / "router-hub.key") == 0o600 and not list(certs.glob("*.csr"))
    b = Bundle.load(tmp_path / "b")
    save_key(generate_key("ed25519", kid="k"), tmp_path / "k")
    root = tmp_path / "root"
    install(b, "router", "hub", root=root)
    for a in ("a0", "a1"):
        install(b, "agent", a, root=root, command_key=tmp_path / "k")
    etc = root / "etc/tclfleet"
    router = start_router(etc / "zenoh/router-hub.json5")
    try:
        s0 = zenoh.open(zenoh_config(etc / "zenoh/agent-a0.json5"))
        s1 = zenoh.open(zenoh_config(etc / "zenoh/agent-a1.json5"))
        got = []
        sub = s1.declare_subscriber(keyexpr.gossip("o", "*"), lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        s0.put(keyexpr.gossip("o", "a0"), b"hello")
        assert wait_for(lambda: got == [b"hello"], 5.0)
        sub.undeclare()
        s0.close()
        s1.close()
    finally:
        stop(router)
