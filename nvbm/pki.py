"""A small PKI for one deployment: a CA, and a key and certificate per vehicle (``nvbm pki``).

Layout of a PKI folder (every folder 0700, every key 0600; keys are never printed or logged)::

    DIR/ca.crt              the root of trust every node is given
    DIR/ca.key              the CA's key: stays on the machine that issues (never deployed)
    DIR/ROLE/NAME.crt       a vehicle's certificate, common name ``ROLE/NAME``, SANs from --host
    DIR/ROLE/NAME.key       its key

``ROLE`` is a vehicle role, :data:`nvbm.messages.keys.VEHICLE_ROLES` (``uav`` runs play and the
front end, ``rover`` the back end and smoother, ``ground`` the station). A vehicle's own folder
needs ``ca.crt`` and its ``ROLE/NAME.{crt,key}``; the rover's also holds the other vehicles'
``.crt`` files (public), from which its access control is generated (:mod:`nvbm.secure`).
Keys are ECDSA P-256, certificates signed SHA-256 (what rustls, Zenoh's TLS, accepts).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from nvbm.messages.errors import NvbmError
from nvbm.messages.keys import VEHICLE_ROLES

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
CA_CERT, CA_KEY = "ca.crt", "ca.key"
DEFAULT_DAYS = 365
MAX_DAYS = 3650


class PkiError(NvbmError):
    """A PKI folder, certificate or key is missing, malformed, expired or not what a node needs."""


@dataclass(frozen=True)
class CertInfo:
    """What ``nvbm pki list`` shows of a certificate (never anything of its key)."""

    path: Path
    common_name: str
    not_after: dt.datetime
    hosts: tuple[str, ...]
    is_ca: bool

    @property
    def expired(self) -> bool:
        return self.not_after <= dt.datetime.now(dt.timezone.utc)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _private_dir(path: Path) -> None:
    """Create ``path`` (and missing parents) 0700; an existing one is tightened to 0700."""
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(path, 0o700)


def _write_key(path: Path, key) -> None:
    """Write ``key`` (PEM, PKCS#8, unencrypted: Zenoh reads it unattended) as a 0600 file, created so
    that it is never readable by others, not even for an instant."""
    from cryptography.hazmat.primitives import serialization

    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _write_cert(path: Path, cert) -> None:
    from cryptography.hazmat.primitives import serialization

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    os.replace(tmp, path)


def check_name(flag: str, value: str) -> None:
    if not _NAME.match(value or ""):
        raise PkiError(f"{flag} {value!r}: expected letters, digits, '_' or '-' (one key chunk)")


def check_role(role: str) -> None:
    if role not in VEHICLE_ROLES:
        raise PkiError(f"--role {role!r}: expected one of {', '.join(VEHICLE_ROLES)}")


def check_days(days: int) -> None:
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise PkiError(f"--days {days}: expected an integer 1..{MAX_DAYS}")


def _load_cert(path: Path):
    from cryptography import x509

    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except FileNotFoundError:
        raise PkiError(f"{path}: certificate not found") from None
    except ValueError as exc:
        raise PkiError(f"{path}: not a PEM X.509 certificate ({exc})") from None


def _load_key(path: Path):
    from cryptography.hazmat.primitives import serialization

    try:
        return serialization.load_pem_private_key(path.read_bytes(), password=None)
    except FileNotFoundError:
        raise PkiError(f"{path}: key not found") from None
    except (ValueError, TypeError):  # never echo the key's content
        raise PkiError(f"{path}: not an unencrypted PEM private key") from None


def _common_name(cert) -> str:
    from cryptography.x509.oid import NameOID

    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def init(pki: Path, *, days: int = MAX_DAYS, name: str = "nvbm deployment CA") -> Path:
    """``nvbm pki init DIR``: a new CA (``ca.key`` 0600, ``ca.crt``) in ``DIR`` (created 0700).
    An existing CA is refused: replacing it would orphan every certificate it signed."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    check_days(days)
    pki = Path(pki)
    if (pki / CA_KEY).exists() or (pki / CA_CERT).exists():
        raise PkiError(f"{pki}: already holds a CA ({CA_CERT}); a new one would orphan every certificate it signed")
    _private_dir(pki)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_key(pki / CA_KEY, key)
    _write_cert(pki / CA_CERT, cert)
    return pki / CA_CERT


def _san(hosts) -> list:
    from cryptography import x509

    out = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9]([A-Za-z0-9\-.]*[A-Za-z0-9])?$", h):
                raise PkiError(f"--host {h!r}: expected a DNS name or an IP address") from None
            out.append(x509.DNSName(h))
    return out


def issue(pki: Path, role: str, name: str, *, hosts=(), days: int = DEFAULT_DAYS,
          not_before: dt.datetime | None = None, not_after: dt.datetime | None = None) -> Path:
    """``nvbm pki issue DIR --role ROLE --name NAME [--host H ...] [--days N]``: a key (0600) and a
    certificate with common name ``ROLE/NAME`` signed by ``DIR``'s CA, valid for client and server
    use (a rover listens, the others connect). Re-issuing replaces the pair: that is a rotation.
    ``not_before``/``not_after`` override the validity (tests make expired certificates)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    check_role(role)
    check_name("--name", name)
    check_days(days)
    pki = Path(pki)
    if not (pki / CA_KEY).is_file():
        raise PkiError(f"{pki}: no CA here ({CA_KEY} missing; `nvbm pki init {pki}` makes one)")
    ca_cert, ca_key = _load_cert(pki / CA_CERT), _load_key(pki / CA_KEY)
    san = _san(hosts)
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    start = not_before or now - dt.timedelta(minutes=5)
    end = not_after or now + dt.timedelta(days=days)
    b = (x509.CertificateBuilder()
         .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{role}/{name}")]))
         .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(start).not_valid_after(end)
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, key_encipherment=False, key_cert_sign=False,
                                      crl_sign=False, content_commitment=False, data_encipherment=False,
                                      key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                        critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if san:
        b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    d = pki / role
    _private_dir(d)
    _write_key(d / f"{name}.key", key)
    _write_cert(d / f"{name}.crt", cert)
    return d / f"{name}.crt"


def info(path: Path) -> CertInfo:
    from cryptography import x509

    cert = _load_cert(path)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        hosts = tuple(str(v) for v in san.get_values_for_type(x509.DNSName)) + tuple(
            str(v) for v in san.get_values_for_type(x509.IPAddress))
    except x509.ExtensionNotFound:
        hosts = ()
    try:
        is_ca = cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    return CertInfo(Path(path), _common_name(cert), cert.not_valid_after_utc, hosts, is_ca)


def certificates(pki: Path) -> list[CertInfo]:
    """The vehicles' certificates in ``pki`` (``ROLE/NAME.crt``), sorted by role and name."""
    pki = Path(pki)
    out = []
    for role in VEHICLE_ROLES:
        d = pki / role
        if d.is_dir():
            out += [info(p) for p in sorted(d.glob("*.crt"))]
    return out


def list_text(pki: Path) -> str:
    """``nvbm pki list DIR``: one line per certificate (CA first): common name, expiry, SANs, whether
    its key is here. Never a key's content."""
    pki = Path(pki)
    if not (pki / CA_CERT).is_file():
        raise PkiError(f"{pki}: no CA certificate ({CA_CERT}); `nvbm pki init {pki}` makes one")
    lines = []
    for c in [info(pki / CA_CERT), *certificates(pki)]:
        key = c.path.with_suffix(".key")
        state = "EXPIRED" if c.expired else "valid"
        lines.append(f"{c.common_name:28s} {state:7s} until {c.not_after:%Y-%m-%d %H:%M} UTC  "
                     f"hosts: {','.join(c.hosts) or '-'}  key: {'here' if key.is_file() else 'absent'}  "
                     f"({c.path.relative_to(pki)})")
    return "\n".join(lines)


@dataclass(frozen=True)
class NodeCredentials:
    """The files a node's TLS config points at (paths only; the key is read by Zenoh, never by nvbm's logs)."""

    ca: Path
    cert: Path
    key: Path
    common_name: str


def _check_private(path: Path) -> None:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise PkiError(f"{path}: key readable by group/others (mode {mode:o}); expected 0600 (chmod 600 {path})")


def node_credentials(pki: Path, node_role: str, name: str) -> NodeCredentials:
    """The CA, certificate and key a node of ``node_role`` (play, frontend, backend, station) called
    ``name`` uses from ``pki``: ``VROLE/NAME.crt`` whose common name must be ``VROLE/NAME`` and which
    must be signed by ``ca.crt`` and valid now. Each failure is one :class:`PkiError` saying which."""
    from cryptography.exceptions import InvalidSignature

    vroles = [v for v, nodes in VEHICLE_ROLES.items() if node_role in nodes]
    if not vroles:
        raise PkiError(f"node role {node_role!r} has no vehicle role (expected one of "
                       f"{', '.join(n for ns in VEHICLE_ROLES.values() for n in ns)})")
    vrole = vroles[0]
    pki = Path(pki)
    if not pki.is_dir():
        raise PkiError(f"--pki {pki}: not a folder (expected ca.crt and {vrole}/{name}.crt, .key)")
    ca_path, cert_path, key_path = pki / CA_CERT, pki / vrole / f"{name}.crt", pki / vrole / f"{name}.key"
    if not cert_path.is_file():
        have = ", ".join(c.common_name for c in certificates(pki)) or "none"
        raise PkiError(f"--pki {pki}: no certificate for {node_role} {name!r} (expected {vrole}/{name}.crt; "
                       f"certificates here: {have})")
    if not key_path.is_file():
        raise PkiError(f"{key_path}: key not found (the certificate {cert_path.name} needs its key)")
    _check_private(key_path)
    ca, cert = _load_cert(ca_path), _load_cert(cert_path)
    cn = _common_name(cert)
    if cn != f"{vrole}/{name}":
        raise PkiError(f"{cert_path}: certificate common name {cn!r} differs from this node's name "
                       f"{vrole}/{name} (--name / --uav must match the certificate)")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise PkiError(f"{cert_path}: not signed by {ca_path} (a certificate of another CA?)") from None
    now = _now()
    if not cert.not_valid_before_utc <= now < cert.not_valid_after_utc:
        raise PkiError(f"{cert_path}: certificate {cn} valid {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to "
                       f"{cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now (issue a new one: nvbm pki issue)")
    pub_c = cert.public_key().public_numbers()
    pub_k = _load_key(key_path).public_key().public_numbers()
    if pub_c != pub_k:
        raise PkiError(f"{key_path}: this key does not belong to {cert_path.name} (re-issue the pair)")
    return NodeCredentials(ca_path, cert_path, key_path, cn)
