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
