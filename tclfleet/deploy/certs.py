"""X.509 material for Zenoh TLS: a fleet CA, router certificates and optional client certificates.

Everything is made with ``cryptography`` (ECDSA P-256, SHA-256), written atomically; private keys
are PKCS#8 PEM with mode 0600, certificates 0644. Zenoh's TLS (rustls + webpki) checks the
router's name against the certificate's **subjectAltName** only, so every router certificate
carries ``DNS:localhost``, ``IP:127.0.0.1`` and the hosts given. Client certificates (for mutual
TLS) carry the principal's name as common name — the name Zenoh's ACL matches with
``cert_common_names``.

Layout written by :func:`make_certs`::

    DIR/ca.pem  DIR/ca.key                      the fleet CA (keep ca.key offline)
    DIR/router-<name>.pem  DIR/router-<name>.key
    DIR/client-<name>.pem  DIR/client-<name>.key
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from tclbase.atomic import atomic_write
from tclbase.schema.types import check_name

HOST_RE = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9\-]{0,61}[A-Za-z0-9])?)*$")
DEFAULT_SAN = ("localhost", "127.0.0.1")


class CertError(ValueError):
    """Invalid request for certificates (message names the argument)."""


@dataclass(frozen=True)
class Written:
    cert: Path
    key: Path | None


def check_host(h: str) -> str:
    """A DNS name or an IP address usable in a subjectAltName."""
    try:
        ipaddress.ip_address(h)
        return h
    except ValueError:
        pass
    if not HOST_RE.match(h) or len(h) > 253:
        raise CertError(f"invalid host {h!r}: expected a DNS name or an IP address")
    return h


def _san(hosts: list[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(k: ec.EllipticCurvePrivateKey) -> bytes:
    return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                           serialization.NoEncryption())


def _cert_pem(c: x509.Certificate) -> bytes:
    return c.public_bytes(serialization.Encoding.PEM)


def _write_pair(out: Path, stem: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey,
                overwrite: bool) -> Written:
    kp, cp = out / f"{stem}.key", out / f"{stem}.pem"
    if not overwrite:
        for p in (kp, cp):
            if p.exists():
                raise FileExistsError(f"{p} exists (use --overwrite to replace them)")
    atomic_write(kp, _key_pem(key), 0o600, overwrite)
    atomic_write(cp, _cert_pem(cert), 0o644, overwrite)
    return Written(cp, kp)


def new_ca(cn: str = "tclfleet CA", days: int = 3650) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    k = _key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    now = dt.datetime.now(dt.UTC)
    c = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(k.public_key())
         .serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                      content_commitment=False, key_encipherment=False, data_encipherment=False,
                                      key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.SubjectKeyIdentifier.from_public_key(k.public_key()), critical=False)
         .sign(k, hashes.SHA256()))
    return c, k


def issue(ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, cn: str, hosts: list[str],
          server: bool, client: bool, days: int = 825) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """An end-entity certificate for ``cn`` with SAN ``hosts`` (serverAuth and/or clientAuth)."""
    k = _key()
    now = dt.datetime.now(dt.UTC)
    eku = [o for o, on in ((ExtendedKeyUsageOID.SERVER_AUTH, server), (ExtendedKeyUsageOID.CLIENT_AUTH, client)) if on]
    b = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
         .issuer_name(ca.subject).public_key(k.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                      content_commitment=False, key_encipherment=False, data_encipherment=False,
                                      key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage(eku), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if hosts:
        b = b.add_extension(_san(hosts), critical=False)
    return b.sign(ca_key, hashes.SHA256()), k


def load_ca(out: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    key = serialization.load_pem_private_key((out / "ca.key").read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertError(f"{out / 'ca.key'}: expected an EC private key")
    return ca, key


def make_certs(out: str | Path, routers: dict[str, list[str]], clients: list[str] = (), overwrite: bool = False,
               ca_cn: str = "tclfleet CA", days: int = 825) -> dict[str, Written]:
    """Write (or reuse) the CA in ``out`` and issue router and client certificates.

    ``routers`` maps a router name to the hosts its certificate names (``localhost`` and
    ``127.0.0.1`` are always added). An existing ``ca.pem``/``ca.key`` pair is reused, so more
    certificates can be issued later under the same CA. Returns ``{label: Written}`` with labels
    ``ca``, ``router-<name>``, ``client-<name>``.
    """
    out = Path(out)
    for n in [*routers, *clients]:
        try:
            check_name(n)
        except ValueError as e:
            raise CertError(str(e)) from None
    if len(set(clients)) != len(list(clients)):
        raise CertError("duplicate client names")
    for hs in routers.values():
        for h in hs:
            check_host(h)
    out.mkdir(parents=True, exist_ok=True)
    res: dict[str, Written] = {}
    if (out / "ca.pem").exists() and (out / "ca.key").exists():
        ca, ca_key = load_ca(out)
        res["ca"] = Written(out / "ca.pem", out / "ca.key")
    else:
        ca, ca_key = new_ca(ca_cn)
        res["ca"] = _write_pair(out, "ca", ca, ca_key, overwrite)
    for name, hosts in routers.items():
        sans = list(dict.fromkeys([*DEFAULT_SAN, *hosts]))
        c, k = issue(ca, ca_key, f"router-{name}", sans, server=True, client=True, days=days)
        res[f"router-{name}"] = _write_pair(out, f"router-{name}", c, k, overwrite)
    for name in clients:
        c, k = issue(ca, ca_key, name, [], server=False, client=True, days=days)
        res[f"client-{name}"] = _write_pair(out, f"client-{name}", c, k, overwrite)
    return res


def describe(path: str | Path) -> dict:
    """Subject CN, SAN entries, issuer CN and validity of a PEM certificate (for ``deploy check``)."""
    c = x509.load_pem_x509_certificate(Path(path).read_bytes())
    try:
        san = c.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = [str(v) for v in san.get_values_for_type(x509.DNSName)] + \
                [str(v) for v in san.get_values_for_type(x509.IPAddress)]
    except x509.ExtensionNotFound:
        names = []
    cn = c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    icn = c.issuer.get_attributes_for_oid(NameOID.COMMON_NAME)
    return {"cn": cn[0].value if cn else None, "issuer": icn[0].value if icn else None, "san": names,
            "not_after": c.not_valid_after_utc.isoformat()}
