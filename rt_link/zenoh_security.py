"""Credentials and access control for the Zenoh bus (docs/security.md).

Nothing here is home-made cryptography: certificates are X.509 (EC P-256, ECDSA-SHA256) made with the
`cryptography` package; the link is Zenoh's TLS with mutual authentication (mTLS); who may put on which key
is Zenoh's own access control, with each subject named by its certificate's common name.

Roles and their certificates' common names: "rtctrl-controller", "rtctrl-plant", "rtctrl-observer" and, for a
router between clients, "rtctrl-router". Every certificate is signed by one CA whose private key is thrown
away once the leaves are signed: nobody, not even the one who made them, can issue another certificate.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROLES = ("controller", "plant", "observer", "router")
DEFAULT_ROLES = ("controller", "plant", "observer")
CN_PREFIX = "rtctrl-"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")
CA_FILE = "ca.pem"
MAX_DAYS = 3650
_DNS_NAME = re.compile(r"[A-Za-z0-9._-]+")


def common_name(role: str) -> str:
    """The certificate common name of a role: "rtctrl-<role>"."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (one of {', '.join(ROLES)})")
    return CN_PREFIX + role


@dataclass(frozen=True)
class Credentials:
    """Where the CA certificate and each role's certificate and key were written."""

    directory: Path
    root_ca: Path
    certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)  # role -> (certificate, private key)
    hosts: tuple[str, ...] = ()  # the names and addresses in the certificates (empty when loaded)

    def for_role(self, role: str) -> dict[str, str]:
        """The `[bus.zenoh]` keys tls_root_ca, tls_cert and tls_key of this role."""
        if role not in self.certs:
            raise ValueError(f"no credentials for role {role!r} in {self.directory} (have {', '.join(self.certs)})")
        cert, key = self.certs[role]
        return {"tls_root_ca": str(self.root_ca), "tls_cert": str(cert), "tls_key": str(key)}

    def files(self) -> list[Path]:
        """Every file written, the CA certificate first."""
        out = [self.root_ca]
        for cert, key in self.certs.values():
            out += [cert, key]
        return out


def load_credentials(directory: Path) -> Credentials:
    """The credentials in a directory written by make_credentials or `rt-ctrl certs` (the roles whose
    certificate and key are both there)."""
    directory = Path(directory)
    ca = directory / CA_FILE
    if not ca.is_file():
        raise ValueError(f"no {CA_FILE} in {directory} (make one with `rt-ctrl certs {directory}`)")
    certs = {r: (directory / f"{r}.pem", directory / f"{r}.key") for r in ROLES
             if (directory / f"{r}.pem").is_file() and (directory / f"{r}.key").is_file()}
    return Credentials(directory=directory, root_ca=ca, certs=certs)


def _check_hosts(hosts: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Addresses (IPv4, IPv6) and DNS names (ASCII letters, digits, '-', '.', '_'), without duplicates."""
    out: list[str] = []
    for h in hosts:
        h = str(h).strip()
        try:
            ipaddress.ip_address(h)
        except ValueError:
            if not h or len(h) > 253 or not _DNS_NAME.fullmatch(h) or ".." in h or h.startswith((".", "-")):
                raise ValueError(f"bad host name or address {h!r} for a certificate") from None
        if h not in out:
            out.append(h)
    return tuple(out)


def _san(hosts: tuple[str, ...]) -> Any:
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _write(path: Path, data: bytes) -> None:
    """Write a new file of mode 0600 (never through a symlink, never over an existing file)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def make_credentials(directory: Path, roles: tuple[str, ...] | list[str] = DEFAULT_ROLES, days: int = 1,
                     hosts: tuple[str, ...] | list[str] = ()) -> Credentials:
    """Write a CA certificate and one certificate + private key per role into `directory`.

    The directory is created (or set) to mode 0700, every file is mode 0600. Each role's certificate has the
    common name "rtctrl-<role>", is valid `days` days (from 5 minutes ago, for clock skew) for both TLS server
    and client use, and names 127.0.0.1, localhost and `hosts` (the addresses or DNS names the other host
    dials, for two hosts). The CA's private key is not kept. Raises ValueError on bad arguments and
    FileExistsError if one of the files is already there.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    roles = tuple(roles)
    if not roles or len(set(roles)) != len(roles):
        raise ValueError(f"roles must be distinct and not empty, got {roles}")
    for r in roles:
        common_name(r)
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise ValueError(f"days must be a whole number 1..{MAX_DAYS}, got {days!r}")
    all_hosts = _check_hosts(LOOPBACK_HOSTS + tuple(hosts))
    directory = Path(directory)
    if directory.is_symlink():
        raise ValueError(f"{directory} is a symbolic link: give the directory itself")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)

    now = _dt.datetime.now(_dt.timezone.utc)
    start, end = now - _dt.timedelta(minutes=5), now + _dt.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rt-ctrl"),
                         x509.NameAttribute(NameOID.COMMON_NAME, f"{CN_PREFIX}ca {os.urandom(4).hex()}")])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(ca_ski, critical=False)
          .sign(ca_key, hashes.SHA256()))
    leaf_usage = x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                               data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                               encipher_only=False, decipher_only=False)
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    ca_path = directory / CA_FILE
    _write(ca_path, ca.public_bytes(serialization.Encoding.PEM))
    certs: dict[str, tuple[Path, Path]] = {}
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rt-ctrl"),
                          x509.NameAttribute(NameOID.COMMON_NAME, common_name(role))])
        cert = (x509.CertificateBuilder().subject_name(name).issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(leaf_usage, critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(_san(all_hosts), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(aki, critical=False)
                .sign(ca_key, hashes.SHA256()))
        cert_path, key_path = directory / f"{role}.pem", directory / f"{role}.key"
        _write(cert_path, cert.public_bytes(serialization.Encoding.PEM))
        _write(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
        certs[role] = (cert_path, key_path)
    return Credentials(directory=directory, root_ca=ca_path, certs=certs, hosts=all_hosts)


def write_certs_command(out_dir: Path, force: bool = False, days: int = 365,
                        hosts: tuple[str, ...] | list[str] = ()) -> list[Path]:
    """`rt-ctrl certs DIR`: credentials for every role (router included) in a new or empty directory.

    Refuses (ValueError, one line) a directory that is not empty unless `force`, which first removes the
    files this command writes (and nothing else). Returns the files written.
    """
    out_dir = Path(out_dir)
    names = [CA_FILE] + [f"{r}.{ext}" for r in ROLES for ext in ("pem", "key")]
    if out_dir.is_symlink():
        raise ValueError(f"certs: {out_dir} is a symbolic link: give the directory itself")
    if out_dir.exists():
        if not out_dir.is_dir():
            raise ValueError(f"certs: {out_dir} exists and is not a directory")
        present = sorted(p.name for p in out_dir.iterdir())
        if present and not force:
            raise ValueError(f"certs: {out_dir} is not empty ({', '.join(present[:4])}"
                             f"{', …' if len(present) > 4 else ''}); use --force to replace the certificates")
        others = [n for n in present if n not in names]
        if others:
            raise ValueError(f"certs: {out_dir} holds other files ({', '.join(others[:4])}); "
                             "choose an empty directory")
        for n in present:
            (out_dir / n).unlink()
    return make_credentials(out_dir, roles=ROLES, days=days, hosts=hosts).files()


# --- access control ---------------------------------------------------------------------------

def acl_config(robot: str, trust_router: bool = False) -> dict[str, Any]:
    """Zenoh `access_control` for the keys of one robot, the same on every node.

    Default deny, both directions. By remote subject (its certificate's common name):
    the plant may put (and delete) on rt/{robot}/state, the controller on rt/{robot}/cmd, each only to the
    other; the controller may put on telemetry and event, which every authenticated node may receive;
    observers may also query rt/{robot}/config, which only the controller answers. Observers
    receive nothing else and put nothing. Subscriptions are allowed where the data may flow; the key
    expressions are exact keys (a subscription to rt/{robot}/** is not one of them: it is denied).
    With `trust_router` (a client's view of its router) the router subject may carry all of it both ways:
    the router, with this same ACL, is then the one that checks who put what.
    """
    ks = f"rt/{robot}/state"
    kc = f"rt/{robot}/cmd"
    kt = [f"rt/{robot}/telemetry", f"rt/{robot}/event"]
    kq = [f"rt/{robot}/config"]
    data = ["put", "delete"]
    sub = ["declare_subscriber"]
    qbl = ["declare_queryable"]
    rules = [
        # who may send data to us (ingress), by key
        _rule("state-in", ["ingress"], data, [ks]),
        _rule("cmd-in", ["ingress"], data, [kc]),
        _rule("telemetry-in", ["ingress"], data, kt),
        # to whom we may send data (egress), by key
        _rule("state-out", ["egress"], data, [ks]),
        _rule("cmd-out", ["egress"], data, [kc]),
        _rule("telemetry-out", ["egress"], data, kt),
        # subscriptions: the receiver declares, the sender learns of it
        _rule("state-sub-in", ["ingress"], sub, [ks]),
        _rule("state-sub-out", ["egress"], sub, [ks]),
        _rule("cmd-sub-in", ["ingress"], sub, [kc]),
        _rule("cmd-sub-out", ["egress"], sub, [kc]),
        _rule("telemetry-sub-in", ["ingress"], sub, kt),
        _rule("telemetry-sub-out", ["egress"], sub, kt),
        # the run's config: the controller side declares a queryable and replies, observers query
        _rule("config-queryable-in", ["ingress"], qbl, kq),
        _rule("config-queryable-out", ["egress"], qbl, kq),
        _rule("config-query-in", ["ingress"], ["query"], kq),
        _rule("config-query-out", ["egress"], ["query"], kq),
        _rule("config-reply-in", ["ingress"], ["reply"], kq),
        _rule("config-reply-out", ["egress"], ["reply"], kq),
    ]
    subjects = [{"id": role, "cert_common_names": [common_name(role)]} for role in ROLES]
    grants = {
        "plant": ["state-in", "cmd-out", "telemetry-out", "cmd-sub-in", "state-sub-out", "telemetry-sub-in",
                  "telemetry-sub-out"],
        "controller": ["cmd-in", "state-out", "telemetry-in", "telemetry-out", "state-sub-in", "cmd-sub-out",
                       "telemetry-sub-in", "telemetry-sub-out", "config-queryable-in", "config-query-out",
                       "config-reply-in"],
        "observer": ["telemetry-out", "telemetry-sub-in", "config-queryable-out", "config-query-in",
                     "config-reply-out"],
    }
    if trust_router:
        grants["router"] = [r["id"] for r in rules]
    policies = [{"id": f"{role}-policy", "subjects": [role], "rules": ids} for role, ids in grants.items()]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}
