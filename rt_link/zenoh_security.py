"""Credentials and access control for the Zenoh bus (docs/security.md).

Nothing here is home-made cryptography: certificates are X.509 (EC P-256, ECDSA-SHA256) made with the
`cryptography` package; the link is Zenoh's TLS with mutual authentication (mTLS); who may put on which key
is Zenoh's own access control, with each subject named by its certificate's common name.

Roles and their certificates' common names: "rtctrl-controller", "rtctrl-plant", "rtctrl-observer" and, for a
router between clients, "rtctrl-router". In a fleet (make_credentials with robots) each robot R has its own
controller and plant, "rtctrl-R-controller" and "rtctrl-R-plant", the observers and routers share
"rtctrl-observer" and "rtctrl-router", and every router carries the whole fleet's ACL (fleet_acl). Every
certificate is signed by one CA whose private key is thrown away once the leaves are signed: nobody, not even
the one who made them, can issue another certificate.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rt_link.base import read_regular_file

ROLES = ("controller", "plant", "observer", "router")
DEFAULT_ROLES = ("controller", "plant", "observer")
ROBOT_ROLES = ("controller", "plant")  # one certificate per robot in a fleet
SHARED_ROLES = ("observer", "router")  # one certificate for the whole fleet
CN_PREFIX = "rtctrl-"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost")
CA_FILE = "ca.pem"
MAX_DAYS = 3650
_DNS_NAME = re.compile(r"[A-Za-z0-9._-]+")
_ROBOT_NAME = re.compile(r"[A-Za-z0-9_-]+")
MAX_ROBOT_NAME = 64


def common_name(role: str, robot: str | None = None) -> str:
    """The certificate common name of a role: "rtctrl-<role>", or "rtctrl-<robot>-<role>" for a robot's
    controller or plant in a fleet (observers and routers are shared: their names take no robot)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (one of {', '.join(ROLES)})")
    if robot is None or role in SHARED_ROLES:
        return CN_PREFIX + role
    return f"{CN_PREFIX}{check_robot(robot)}-{role}"


def check_robot(robot: str) -> str:
    """A robot name as a key chunk and a file name part: 1..64 of ASCII letters, digits, '_' and '-'."""
    if not isinstance(robot, str) or not 0 < len(robot) <= MAX_ROBOT_NAME or not _ROBOT_NAME.fullmatch(robot):
        raise ValueError(f"robot name {robot!r} must be 1..{MAX_ROBOT_NAME} ASCII letters, digits, '_' or '-' "
                         "(a key chunk: no '/', '*', '$', '?', '#')")
    return robot


def check_robots(robots: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Robot names, each checked; duplicates refused, and names that differ only in case (their files would
    collide on a case-insensitive file system)."""
    out = tuple(check_robot(r) for r in robots)
    seen: dict[str, str] = {}
    for r in out:
        if r.lower() in seen:
            why = "twice" if seen[r.lower()] == r else f"and {seen[r.lower()]!r} (file names differ only in case)"
            raise ValueError(f"robot {r!r} given {why}")
        seen[r.lower()] = r
    return out


def robot_of(cn: str) -> tuple[str, str] | None:
    """(robot, role) of a per-robot common name "rtctrl-<robot>-<role>", or None for any other name."""
    if not cn.startswith(CN_PREFIX):
        return None
    rest = cn[len(CN_PREFIX):]
    for role in ROBOT_ROLES:
        robot = rest[: -len(role) - 1]
        if rest.endswith("-" + role) and robot and _ROBOT_NAME.fullmatch(robot) and len(robot) <= MAX_ROBOT_NAME:
            return robot, role
    return None


def cert_common_name(path: str | Path) -> str:
    """The subject common name of a PEM certificate file; "" when it has none or cannot be read (a missing,
    unreadable or malformed file, never waited on: the session's own checks then say what is wrong)."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        _, data = read_regular_file(str(path), 1 << 20)
        names = x509.load_pem_x509_certificate(data).subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    except (OSError, ValueError):
        return ""
    return str(names[0].value) if names else ""


def _stem(role: str, robot: str | None = None) -> str:
    """The file name stem of a role's certificate and key: "<role>", or "<robot>-<role>" in a fleet."""
    return role if robot is None or role in SHARED_ROLES else f"{robot}-{role}"


@dataclass(frozen=True)
class Credentials:
    """Where the CA certificate and each role's certificate and key were written."""

    directory: Path
    root_ca: Path
    # file stem ("<role>", or "<robot>-<role>" for a robot's controller or plant) -> (certificate, private key)
    certs: dict[str, tuple[Path, Path]] = field(default_factory=dict)
    hosts: tuple[str, ...] = ()  # the names and addresses in the certificates (empty when loaded)
    robots: tuple[str, ...] = ()  # the robots with certificates of their own (a fleet's set)

    def for_role(self, role: str, robot: str | None = None) -> dict[str, str]:
        """The `[bus.zenoh]` keys tls_root_ca, tls_cert and tls_key of this role (of this robot, in a fleet's
        set: its controller or plant; observers and routers are shared, whatever the robot)."""
        stem = _stem(role, robot)
        if stem not in self.certs:
            what = f"role {role!r}" + (f" of robot {robot!r}" if stem != role else "")
            raise ValueError(f"no credentials for {what} in {self.directory} (have {', '.join(self.certs)})")
        cert, key = self.certs[stem]
        return {"tls_root_ca": str(self.root_ca), "tls_cert": str(cert), "tls_key": str(key)}

    def files(self) -> list[Path]:
        """Every file written, the CA certificate first."""
        out = [self.root_ca]
        for cert, key in self.certs.values():
            out += [cert, key]
        return out


def load_credentials(directory: Path) -> Credentials:
    """The credentials in a directory written by make_credentials or `rt-ctrl certs` (the roles whose
    certificate and key are both there, a fleet's per-robot "<robot>-<role>" files included)."""
    directory = Path(directory)
    ca = directory / CA_FILE
    if not ca.is_file():
        raise ValueError(f"no {CA_FILE} in {directory} (make one with `rt-ctrl certs {directory}`)")
    stems = sorted(p.name[:-4] for p in directory.iterdir() if p.name.endswith(".pem") and p.name != CA_FILE)
    robots = [r for r, _ in filter(None, (robot_of(CN_PREFIX + st) for st in stems))]
    robots = list(dict.fromkeys(robots))
    wanted = list(ROLES) + [_stem(role, r) for r in robots for role in ROBOT_ROLES]
    certs = {st: (directory / f"{st}.pem", directory / f"{st}.key") for st in wanted
             if (directory / f"{st}.pem").is_file() and (directory / f"{st}.key").is_file()}
    return Credentials(directory=directory, root_ca=ca, certs=certs,
                       robots=tuple(r for r in robots if any(_stem(x, r) in certs for x in ROBOT_ROLES)))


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


def make_credentials(directory: Path, roles: tuple[str, ...] | list[str] | None = None, days: int = 1,
                     hosts: tuple[str, ...] | list[str] = (), robots: tuple[str, ...] | list[str] = ()) -> Credentials:
    """Write a CA certificate and one certificate + private key per role into `directory`.

    The directory is created (or set) to mode 0700, every file is mode 0600. Each role's certificate has the
    common name "rtctrl-<role>", is valid `days` days (from 5 minutes ago, for clock skew) for both TLS server
    and client use, and names 127.0.0.1, localhost and `hosts` (the addresses or DNS names the other host
    dials, for two hosts). The CA's private key is not kept. Raises ValueError on bad arguments and
    FileExistsError if one of the files is already there.

    `roles` defaults to controller, plant and observer. With `robots` (a fleet: robot names as key chunks,
    distinct), `roles` defaults to all four: the controller and the plant are made once per robot R, as
    "R-controller.pem/.key" and "R-plant.pem/.key" with the common names "rtctrl-R-controller" and
    "rtctrl-R-plant"; observer and router once for the fleet, as without robots.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    robots = check_robots(tuple(robots))
    roles = tuple(roles) if roles is not None else ROLES if robots else DEFAULT_ROLES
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
    leaves = [(role, None) for role in roles if not robots or role in SHARED_ROLES]
    leaves += [(role, r) for r in robots for role in roles if role in ROBOT_ROLES]
    for role, robot in leaves:
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rt-ctrl"),
                          x509.NameAttribute(NameOID.COMMON_NAME, common_name(role, robot))])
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
        stem = _stem(role, robot)
        cert_path, key_path = directory / f"{stem}.pem", directory / f"{stem}.key"
        _write(cert_path, cert.public_bytes(serialization.Encoding.PEM))
        _write(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
        certs[stem] = (cert_path, key_path)
    return Credentials(directory=directory, root_ca=ca_path, certs=certs, hosts=all_hosts,
                       robots=robots if any(r in ROBOT_ROLES for r in roles) else ())


def write_certs_command(out_dir: Path, force: bool = False, days: int = 365,
                        hosts: tuple[str, ...] | list[str] = (),
                        robots: tuple[str, ...] | list[str] = ()) -> list[Path]:
    """`rt-ctrl certs DIR [--robot R ...]`: credentials for every role (router included) in a new or empty
    directory; with robots, a fleet's set (a controller and a plant per robot, make_credentials).

    Refuses (ValueError, one line) a directory that is not empty unless `force`, which first removes the
    files this command writes (of any robot: every "<robot>-controller|plant" pair) and nothing else.
    Returns the files written.
    """
    out_dir = Path(out_dir)
    try:
        robots = check_robots(tuple(robots))
    except ValueError as exc:
        raise ValueError(f"certs: {exc}") from None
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
        others = [n for n in present if n not in names and not _fleet_file(n)]
        if others:
            raise ValueError(f"certs: {out_dir} holds other files ({', '.join(others[:4])}); "
                             "choose an empty directory")
        for n in present:
            (out_dir / n).unlink()
    return make_credentials(out_dir, roles=ROLES, days=days, hosts=hosts, robots=robots).files()


def _fleet_file(name: str) -> bool:
    """Is this a per-robot file of a fleet's set ("<robot>-controller.pem", "<robot>-plant.key", ...)?"""
    stem, dot, ext = name.rpartition(".")
    return bool(dot) and ext in ("pem", "key") and robot_of(CN_PREFIX + stem) is not None


# --- access control ---------------------------------------------------------------------------

# What zenoh.ext's advanced publisher (cache, publisher detection, heartbeat) and advanced subscriber (history,
# late publishers, heartbeat recovery, subscriber detection) exchange beyond put and subscribe on a telemetry or
# event KEY: rule id -> (flow, subject, messages on KEY/@adv/**, messages on KEY itself). `**` does not match
# the verbatim chunk @adv: these need rules of their own. Measured (eclipse-zenoh 1.10.2) through a fleet router
# with default deny, each message kind taken away in turn (docs/security.md, "A fleet"): the publisher's cache
# queryable, the subscriber's history query and the cache's replies (which carry KEY itself, not an @adv key)
# are needed for a late joiner's history; the heartbeat puts and both sides' liveliness tokens are sent (a
# router without them denies them, by its TRACE log) for miss detection and publisher/subscriber detection.
# Nothing else was seen on these keys (liveliness subscribers and queries go unchecked as interests).
ADV_RULES: dict[str, tuple[str, str, list[str], list[str]]] = {
    "adv-from-publisher": ("ingress", "controller", ["put", "declare_queryable", "liveliness_token"], ["reply"]),
    "adv-to-publisher": ("egress", "controller", ["query"], []),
    "adv-from-subscriber": ("ingress", "observer", ["query", "liveliness_token"], []),
    "adv-to-subscriber": ("egress", "observer", ["put"], ["reply"]),
}


def acl_config(robot: str, trust_router: bool = False, per_robot: bool = False) -> dict[str, Any]:
    """Zenoh `access_control` for the keys of one robot, the same on every node.

    Default deny, both directions. By remote subject (its certificate's common name):
    the plant may put (and delete) on rt/{robot}/state, the controller on rt/{robot}/cmd, each only to the
    other; the controller may put on telemetry and event, which every authenticated node may receive;
    observers may also query rt/{robot}/config, which only the controller answers. Observers
    receive nothing else and put nothing. Subscriptions are allowed where the data may flow; the key
    expressions are exact keys (a subscription to rt/{robot}/** is not one of them: it is denied).
    With `trust_router` (a client's view of its router) the router subject may carry all of it both ways:
    the router, with this same ACL, is then the one that checks who put what.

    `per_robot` (a fleet's node): the controller and the plant are this robot's, "rtctrl-{robot}-controller"
    and "rtctrl-{robot}-plant", and the controller's advanced publisher may serve observers' advanced
    subscribers on the telemetry and event keys' @adv/** (history for late joiners, ADV_*).
    """
    rules, grants = _robot_rules(robot, advanced=per_robot)
    names = {role: common_name(role, robot if per_robot else None) for role in ROLES}
    subjects = [{"id": role, "cert_common_names": [names[role]]} for role in ROLES]
    if trust_router:
        grants["router"] = [r["id"] for r in rules]
    policies = [{"id": f"{role}-policy", "subjects": [role], "rules": ids} for role, ids in grants.items()]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def fleet_acl(robots: tuple[str, ...] | list[str], trust_router: bool = True) -> dict[str, Any]:
    """Zenoh `access_control` of a fleet's router: every robot's acl_config(robot, per_robot=True) in one.

    Each robot's rules keep their meaning with ids "{robot}:{rule}" and are granted to that robot's
    controller and plant ("rtctrl-{robot}-controller", "rtctrl-{robot}-plant") only: A's controller may put
    on rt/A/cmd, never on rt/B/cmd. Observers ("rtctrl-observer") may receive every robot's telemetry and
    events (advanced subscribers included) and query every robot's config. With `trust_router` the router
    subject ("rtctrl-router") may carry all of it both ways: across a router-to-router link the far router
    sees the near router's name, not the sender's, so each edge router checks its own clients and trusts
    the others (Zenoh enforces the ACL only where a message enters from its sender).
    """
    robots = check_robots(tuple(robots))
    if not robots:
        raise ValueError("a fleet's ACL needs at least one robot")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    shared: dict[str, list[str]] = {"observer": [], "router": []}
    for robot in robots:
        own, grants = _robot_rules(robot, advanced=True)
        for r in own:
            r["id"] = f"{robot}:{r['id']}"
        rules += own
        for role in ROBOT_ROLES:
            subjects.append({"id": f"{robot}-{role}", "cert_common_names": [common_name(role, robot)]})
            policies.append({"id": f"{robot}-{role}-policy", "subjects": [f"{robot}-{role}"],
                             "rules": [f"{robot}:{i}" for i in grants[role]]})
        shared["observer"] += [f"{robot}:{i}" for i in grants["observer"]]
        shared["router"] += [r["id"] for r in own]
    if not trust_router:
        del shared["router"]
    for role, ids in shared.items():
        subjects.append({"id": role, "cert_common_names": [common_name(role)]})
        policies.append({"id": f"{role}-policy", "subjects": [role], "rules": ids})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _robot_rules(robot: str, advanced: bool = False) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """One robot's rules and the ids granted to each of its roles' subjects (acl_config)."""
    ks = f"rt/{robot}/state"
    kc = f"rt/{robot}/cmd"
    # the run's config is also put once on its key (a cached advanced publisher: recorders that join late get it)
    kt = [f"rt/{robot}/telemetry", f"rt/{robot}/event", f"rt/{robot}/config"]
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
    grants = {
        "plant": ["state-in", "cmd-out", "telemetry-out", "cmd-sub-in", "state-sub-out", "telemetry-sub-in",
                  "telemetry-sub-out"],
        "controller": ["cmd-in", "state-out", "telemetry-in", "telemetry-out", "state-sub-in", "cmd-sub-out",
                       "telemetry-sub-in", "telemetry-sub-out", "config-queryable-in", "config-query-out",
                       "config-reply-in"],
        "observer": ["telemetry-out", "telemetry-sub-in", "config-queryable-out", "config-query-in",
                     "config-reply-out"],
    }
    if advanced:  # zenoh.ext's advanced publisher (the controller's side) and subscribers (observers')
        ka = [f"{k}/@adv/**" for k in kt]
        for rid, (flow, role, on_adv, on_key) in ADV_RULES.items():
            for ident, messages, keys in ((rid, on_adv, ka), (rid + "-key", on_key, kt)):
                if messages:
                    rules.append(_rule(ident, [flow], list(messages), keys))
                    grants[role].append(ident)
        # a router carries all of it both ways (a client's own ACL sees only its router: what it sends is egress)
        for ident, part, keys in (("adv-router", 2, ka), ("adv-router-key", 3, kt)):
            messages = sorted({m for entry in ADV_RULES.values() for m in entry[part]})
            if messages:
                rules.append(_rule(ident, ["ingress", "egress"], messages, keys))
    return rules, grants


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}
