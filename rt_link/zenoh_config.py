"""The Zenoh bus settings and key expressions, as plain data: no session, no I/O (docs/wire-format.md).

Keys: rt/{robot}/state (plant -> controller), rt/{robot}/cmd (controller -> plant),
rt/{robot}/telemetry and rt/{robot}/event. `ZenohConfig` is the `[bus.zenoh]` section: it checks
itself, gives each role's endpoints (the controller listens on `listen` and dials `connect`; the
plant and observers dial `connect`, or the controller's `listen` when `connect` is empty) and the
JSON5 values of its zenoh.Config (`zenoh_values`), TLS and the access control included
(docs/security.md). rt_link.zenoh_bus opens sessions and ports from it. The only file read here is the
node's own certificate, for its common name: "rtctrl-{robot}-{role}" makes the access control a fleet's
(per-robot names), any other name the single robot's.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any

from rt_link.zenoh_security import acl_config, cert_common_name, check_robots, fleet_acl, robot_of

ROLES = ("controller", "plant", "observer", "router")
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
AUTHS = ("auto", "none")
NO_CREDENTIALS = ("bus.zenoh.auth = \"auto\" needs certificates: run `rt-ctrl certs DIR` and set "
                  "bus.zenoh.tls_root_ca, tls_cert and tls_key to this node's files (docs/security.md), "
                  "or set bus.zenoh.auth = \"none\" for an unauthenticated bus")


@dataclass
class Keys:
    """The key expressions of one robot: rt/{robot}/{what}."""

    robot: str

    def key(self, what: str) -> str:
        return f"rt/{self.robot}/{what}"

    state = property(lambda self: self.key("state"))  # plant -> controller
    cmd = property(lambda self: self.key("cmd"))  # controller -> plant
    telemetry = property(lambda self: self.key("telemetry"))
    event = property(lambda self: self.key("event"))


@dataclass
class ZenohConfig:
    """The `[bus.zenoh]` section (plus `bus.robot`) and a few settings for code and tests."""

    mode: str = "peer"  # peer | client | router
    listen: list[str] = field(default_factory=lambda: [DEFAULT_LISTEN])
    connect: list[str] = field(default_factory=list)
    tls_root_ca: str = ""  # paths; passed to transport/link/tls/...
    tls_cert: str = ""
    tls_key: str = ""
    auth: str = "auto"  # "auto": TLS + mTLS + access control when the three tls_* files are set; "none": plain
    robot: str = "arm"
    ring: int = 16  # RingChannel capacity of the state/cmd subscribers
    multicast_scouting: bool = False
    gossip: bool = False
    overrides: dict[str, str] = field(default_factory=dict)  # raw JSON5 values by config path, applied last
    # A fleet's robots (not a [bus.zenoh] key: `rt-ctrl router --robot A --robot B`, `rt-ctrl record`). A router
    # with a fleet carries the whole fleet's ACL (fleet_acl); so does a client with a shared certificate (an
    # observer). Empty: the single robot `robot`.
    fleet: list[str] = field(default_factory=list)

    @classmethod
    def from_section(cls, section: dict[str, Any], robot: str = "arm") -> ZenohConfig:
        """From a `[bus.zenoh]` table (missing keys take the defaults)."""
        known = {"mode", "listen", "connect", "tls_root_ca", "tls_cert", "tls_key", "auth"}
        extra = set(section) - known
        if extra:
            raise ValueError(f"bus.zenoh: unknown key(s) {', '.join(sorted(extra))}")
        cfg = cls(robot=robot, **{k: (list(v) if isinstance(v, list) else v) for k, v in section.items()})
        cfg.validate()
        return cfg

    @classmethod
    def from_config(cls, config: Any) -> ZenohConfig:
        """From an rt_ctrl.config.Config; auth "auto" without credentials is a ValueError (NO_CREDENTIALS).

        `rt-ctrl run` and `sim --bus zenoh` give each node per-run credentials before they get here.
        """
        bus = config.section("bus")
        cfg = cls.from_section(dict(bus.get("zenoh", {})), robot=str(bus.get("robot", "arm")))
        if cfg.auth == "auto" and not cfg.tls_cert:
            raise ValueError(NO_CREDENTIALS)
        return cfg

    @property
    def keys(self) -> Keys:
        return Keys(self.robot)

    @property
    def authenticated(self) -> bool:
        """True when sessions use TLS with mutual authentication and the access control (auth "auto" with
        credentials). False means plain TCP that anyone who can reach the endpoint can drive."""
        return self.auth == "auto" and bool(self.tls_cert)

    def link_endpoints(self, role: str) -> tuple[list[str], list[str]]:
        """(listen, connect) as sessions use them: when authenticated, tcp/ endpoints become tls/ ones."""
        listen, connect = self.endpoints(role)
        if self.authenticated:
            listen, connect = [_as_tls(e) for e in listen], [_as_tls(e) for e in connect]
        return listen, connect

    def validate(self) -> None:
        """Raise ValueError naming the first bad setting."""
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"bus.zenoh.mode = {self.mode!r} is not one of peer, client, router")
        if not self.robot or any(c in self.robot for c in "/*$?#"):
            raise ValueError(f"bus.robot = {self.robot!r} must be a non-empty key chunk (no / * $ ? #)")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise ValueError(f"bus.zenoh.{name} must be a list of endpoints like {DEFAULT_LISTEN!r}")
        if self.ring < 1:
            raise ValueError("ring capacity must be >= 1")
        if not isinstance(self.fleet, list):
            raise ValueError("the fleet must be a list of robot names")
        check_robots(self.fleet)
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("bus.zenoh: tls_cert and tls_key go together")
        if self.auth not in AUTHS:
            raise ValueError(f"bus.zenoh.auth = {self.auth!r} is not one of {', '.join(AUTHS)}")
        if self.authenticated:
            if not self.tls_root_ca:
                raise ValueError("bus.zenoh: tls_cert needs tls_root_ca (the CA that signed every node's certificate)")
            for name in ("listen", "connect"):
                for e in getattr(self, name):
                    if not e.startswith(("tcp/", "tls/")):
                        raise ValueError(f"bus.zenoh.{name}: {e!r}: with credentials only tls/ (or tcp/, used as "
                                         "tls/) endpoints are allowed")

    def endpoints(self, role: str) -> tuple[list[str], list[str]]:
        """(listen, connect) endpoints of a node with this role."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        if role in ("controller", "router"):
            listen = [] if self.mode == "client" else list(self.listen)
            connect = list(self.connect)
        else:
            listen = []
            connect = list(self.connect or self.listen)
        if self.mode == "client" and not connect:
            raise ValueError("bus.zenoh: mode 'client' needs a router in bus.zenoh.connect")
        return listen, connect

    def zenoh_config(self, role: str) -> Any:
        """The zenoh.Config of a node with this role (the only use of zenoh here)."""
        import zenoh

        conf = zenoh.Config()
        for key, value in self.zenoh_values(role).items():
            try:
                conf.insert_json5(key, value)
            except Exception as exc:  # zenoh raises ZError, whose text names the key
                raise ValueError(f"zenoh config {key} = {value}: {_short(exc)}") from None
        return conf

    def zenoh_values(self, role: str) -> dict[str, str]:
        """The JSON5 values by config path that zenoh_config inserts (for docs, tests and debugging)."""
        self.validate()
        listen, connect = self.link_endpoints(role)
        mode = "router" if role == "router" else self.mode
        values: dict[str, str] = {
            "mode": json.dumps(mode),
            "listen/endpoints": json.dumps(listen),
            "connect/endpoints": json.dumps(connect),
            "scouting/multicast/enabled": json.dumps(self.multicast_scouting),
            "scouting/gossip/enabled": json.dumps(self.gossip),
            # dial again soon when the other side is not up yet (the default starts at 1 s)
            "connect/retry": json.dumps({"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 2}),
        }
        tls = "transport/link/tls/"
        if self.tls_root_ca:
            values[tls + "root_ca_certificate"] = json.dumps(self.tls_root_ca)
        if self.tls_cert:
            for side in ("listen", "connect"):
                values[f"{tls}{side}_certificate"] = json.dumps(self.tls_cert)
                values[f"{tls}{side}_private_key"] = json.dumps(self.tls_key)
            if self.tls_root_ca:
                values[tls + "enable_mtls"] = "true"
        if self.authenticated:
            values[tls + "verify_name_on_connect"] = "true"  # the dialled name must be in the peer's certificate
            values["transport/link/protocols"] = json.dumps(["tls"])  # no plain link, in or out
            values["access_control"] = json.dumps(self.access_control(role))
        values.update(self.overrides)
        return values

    def access_control(self, role: str) -> dict[str, Any]:
        """The Zenoh `access_control` of a node with this role (docs/security.md).

        A router with a fleet: fleet_acl(fleet). A node whose certificate is a robot's own
        ("rtctrl-{robot}-controller|plant"): that robot's acl_config with per-robot names (ValueError when
        the robot is not bus.robot). A node with a shared certificate and a fleet (an observer):
        fleet_acl(fleet). Otherwise the single robot's acl_config, as before fleets. Clients trust their
        router to carry the data; the router, with the same rules, checks who put what.
        """
        trust_router = self.mode == "client" and role != "router"
        if role == "router":
            return fleet_acl(self.fleet) if self.fleet else acl_config(self.robot)
        cn = cert_common_name(self.tls_cert)
        own = robot_of(cn)
        if own is not None:
            if own[0] != self.robot:
                raise ValueError(f"bus.zenoh.tls_cert is robot {own[0]!r}'s ({cn}) but bus.robot = {self.robot!r}")
            return acl_config(self.robot, trust_router=trust_router, per_robot=True)
        if self.fleet:
            return fleet_acl(self.fleet, trust_router=trust_router)
        return acl_config(self.robot, trust_router=trust_router)


def _as_tls(endpoint: str) -> str:
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint


def _short(exc: BaseException) -> str:
    """Zenoh's error text without the Rust source locations."""
    return re.sub(r" at /\S+?\.rs:\d+\.?", "", str(exc)).strip()
