"""The cluster's certificates: one CA, and one certificate per role, named by its role.

Every link is mutual TLS: each side shows a certificate the cluster's CA signed, and the
router's access control grants what a role may do by the certificate's common name
(``coordinator``, ``worker``, ``plant-sim``, ``viewer`` for the dashboard; the router's own
is ``router``). A client's
certificate is named by its user (``client`` by default, ``admin`` for the one who may act
on every job). A directory holds ``ca.pem`` and, per name it serves, ``{name}.pem`` and
``{name}.key``; ``ca.key`` stays only where certificates are issued. Revoking means a new
CA: issue every certificate again and restart the cluster.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.serialization import pkcs12
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from inkjet.runtime.roles import ROLES, SERVICES

_USER = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
VALID_DAYS = 825  # the longest validity common TLS stacks accept for a leaf
CA_VALID_DAYS = 3650
NAMES = ("localhost", "router", "host.docker.internal")
"""Host names every certificate answers to: loopback, the compose router's name, and the
name containers reach their host by. Others (a LAN name or address) are added per cluster."""


class CertificateError(ValueError):
    """Certificates missing, unreadable or not issued by the cluster's CA."""


@dataclass(frozen=True)
class Identity:
    """The files one role presents: its certificate and key, and the CA it trusts."""

    ca: Path
    certificate: Path
    key: Path

    @classmethod
    def of(cls, directory: Path, name: str) -> Identity:
        """The files of ``name`` (a role, or a client's user) in ``directory``, checked."""
        check_name(name)
        identity = cls(directory / "ca.pem", directory / f"{name}.pem", directory / f"{name}.key")
        missing = [
            str(p) for p in (identity.ca, identity.certificate, identity.key) if not p.is_file()
        ]
        if missing:
            raise CertificateError(
                f"no {name} certificate in {directory}: missing {', '.join(missing)}; "
                f"create them with `inkjet cluster certs {directory}`"
            )
        check_identity(identity, name)
        return identity


def _load_certificate(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError) as err:
        raise CertificateError(f"{path} is not a readable PEM certificate ({err})") from None


def _common_name(certificate: x509.Certificate) -> str:
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else "(none)"


def _check_dates(path: Path, certificate: x509.Certificate, now: datetime.datetime) -> None:
    start, end = certificate.not_valid_before_utc, certificate.not_valid_after_utc
    when = f"this host's clock says {now:%Y-%m-%d %H:%M} UTC"
    if now > end:
        raise CertificateError(
            f"{path} expired on {end:%Y-%m-%d %H:%M} UTC ({when}); issue a new one"
        )
    if now < start:
        raise CertificateError(
            f"{path} is not valid before {start:%Y-%m-%d %H:%M} UTC ({when}): check the clock"
        )


def check_identity(identity: Identity, name: str, now: datetime.datetime | None = None) -> None:
    """Refuse at start, naming the file and the fault, what the TLS handshake would refuse
    later with an opaque error on every link: a certificate of another role, expired or not
    yet valid, not signed by the CA beside it, or a key that is not its own."""
    now = now or _now()
    ca = _load_certificate(identity.ca)
    _check_dates(identity.ca, ca, now)
    certificate = _load_certificate(identity.certificate)
    holder = _common_name(certificate)
    if holder != name:
        raise CertificateError(
            f"{identity.certificate} is the certificate of {holder!r}, not of {name!r}: "
            f"issue one with `inkjet cluster certs CA_DIR --issue {name}`"
        )
    _check_dates(identity.certificate, certificate, now)
    try:
        certificate.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise CertificateError(
            f"{identity.certificate} was not issued by the CA in {identity.ca} "
            "(certificates of another cluster?)"
        ) from None
    try:
        key = serialization.load_pem_private_key(identity.key.read_bytes(), None)
    except (OSError, ValueError, TypeError) as err:
        raise CertificateError(
            f"{identity.key} is not a readable PEM private key ({err})"
        ) from None
    if key.public_key() != certificate.public_key():
        raise CertificateError(f"{identity.key} is not the key of {identity.certificate}")


def check_name(name: str) -> str:
    """A certificate's name: a service role, or a user name that is not one."""
    if not _USER.match(name):
        raise CertificateError(
            f"certificate name {name!r}: letters, digits, '_', '.' and '-', at most 64"
        )
    return name


def check_user(user: str) -> str:
    """A client's user name, which must not pass for a service's role."""
    if user in SERVICES:
        raise CertificateError(f"user {user!r} is a service's role; pick another name")
    return check_name(user)


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """A private key readable by its owner only (written so, never chmod-ed afterwards)."""
    data = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(data)


def _write_certificate(path: Path, certificate: x509.Certificate) -> None:
    path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))


def create_ca(directory: Path) -> None:
    """A new CA in ``directory`` (ca.pem, ca.key), replacing any CA there."""
    directory.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "inkjet-dmpc cluster CA")])
    now = _now()
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=CA_VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(key, hashes.SHA256())
    )
    _write_key(directory / "ca.key", key)
    _write_certificate(directory / "ca.pem", certificate)


def issue(
    ca_directory: Path, role: str, out: Path | None = None, hosts: Sequence[str] = ()
) -> Identity:
    """A certificate for ``role`` (or a client's user) signed by the CA in ``ca_directory``,
    written to ``out``.

    Its common name is the role (what access control matches); it answers to the names in
    :data:`NAMES`, to 127.0.0.1 and ::1 and to ``hosts`` (names or addresses the router is
    reached by), and serves as client and server.
    """
    check_name(role)
    out = out or ca_directory
    try:
        ca_key = serialization.load_pem_private_key((ca_directory / "ca.key").read_bytes(), None)
        ca = x509.load_pem_x509_certificate((ca_directory / "ca.pem").read_bytes())
    except (OSError, ValueError) as err:
        raise CertificateError(f"no usable CA in {ca_directory} ({err})") from None
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise CertificateError(f"{ca_directory / 'ca.key'} is not this tool's CA key")
    key = ec.generate_private_key(ec.SECP256R1())
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(("127.0.0.1", "::1", *NAMES, *hosts)):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    now = _now()
    certificate = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    out.mkdir(parents=True, exist_ok=True)
    if out != ca_directory:
        (out / "ca.pem").write_bytes((ca_directory / "ca.pem").read_bytes())
    _write_key(out / f"{role}.key", key)
    _write_certificate(out / f"{role}.pem", certificate)
    return Identity(out / "ca.pem", out / f"{role}.pem", out / f"{role}.key")


def create_cluster(directory: Path, hosts: Sequence[str] = ()) -> list[Identity]:
    """A new CA and a certificate for every role, all in ``directory``."""
    create_ca(directory)
    return [issue(directory, role, hosts=hosts) for role in ROLES]


def hand_over(identities: Sequence[Identity], owner: str) -> None:
    """Give the certificates and keys to ``owner`` (``UID[:GID]``), e.g. a container's user,
    which must read its key while it stays unreadable to everyone else."""
    uid, _, gid = owner.partition(":")
    try:
        ids = int(uid), int(gid or uid)
    except ValueError:
        raise CertificateError(f"owner {owner!r} is not UID or UID:GID (numbers)") from None
    try:
        for identity in identities:
            for path in (identity.ca, identity.certificate, identity.key):
                os.chown(path, *ids)
    except PermissionError:
        raise CertificateError(
            f"cannot give the certificates to {owner}: changing owners needs root "
            "(run the command with sudo)"
        ) from None


def export_browser(identity: Identity, password: bytes) -> Path:
    """The user's certificate and key as PKCS#12 beside them (``{user}.p12``), for a
    browser to import and show the dashboard; ``password`` protects the file."""
    if not password:
        raise CertificateError("a browser's certificate file needs a password to protect its key")
    key = serialization.load_pem_private_key(identity.key.read_bytes(), None)
    certificate = x509.load_pem_x509_certificate(identity.certificate.read_bytes())
    ca = x509.load_pem_x509_certificate(identity.ca.read_bytes())
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise CertificateError(f"{identity.key} is not this tool's kind of key")
    name = identity.certificate.stem
    data = pkcs12.serialize_key_and_certificates(
        name.encode(), key, certificate, [ca], serialization.BestAvailableEncryption(password)
    )
    path = identity.certificate.with_suffix(".p12")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as out:
        out.write(data)
    return path


def users_in(directory: Path) -> list[str]:
    """The client users whose certificates ``directory`` holds (every name but the services')."""
    names = sorted(p.stem for p in directory.glob("*.pem") if p.stem != "ca")
    return [n for n in names if n not in SERVICES and (directory / f"{n}.key").is_file()]


def ensure_cluster(directory: Path) -> bool:
    """Create the cluster's certificates unless every role's are there; True if any made.

    With a CA already there only the missing roles' are issued (a role added in a newer
    version, say), so the certificates handed out before keep working.
    """
    if not (directory / "ca.key").is_file():
        create_cluster(directory)
        return True
    missing = [role for role in ROLES if not (directory / f"{role}.pem").is_file()]
    for role in missing:
        issue(directory, role)
    return bool(missing)
