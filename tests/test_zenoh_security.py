"""Zenoh security: credentials, the access control, and real sessions under attack (docs/security.md).

The attackers are real Zenoh sessions in other processes (tests/_zenoh_peer.py forge) dialling the
controller's TLS listener: without a certificate, over plain TCP, with another CA's certificate, with the
observer's certificate and with the controller's certificate (which may not put states).
"""

from __future__ import annotations

import ipaddress
import json
import os
import stat
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest
import zenoh
from _hostnet import free_port
from cryptography import x509
from cryptography.x509.oid import NameOID
from cryptography.x509.verification import PolicyBuilder, Store

from rt_ctrl.config import load_config
from rt_link.base import BusError, CmdMsg, StateMsg
from rt_link.codec import StateCodec
from rt_link.zenoh_bus import MAX_FRAME, open_controller, open_plant, open_router, open_session
from rt_link.zenoh_config import NO_CREDENTIALS, ZenohConfig
from rt_link.zenoh_security import (
    ROLES,
    Credentials,
    acl_config,
    load_credentials,
    make_credentials,
    write_certs_command,
)

PEER = str(Path(__file__).with_name("_zenoh_peer.py"))
N = 2


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Credentials:
    return make_credentials(tmp_path_factory.mktemp("zsec") / "creds")


@pytest.fixture(scope="module")
def rogue(tmp_path_factory: pytest.TempPathFactory) -> Credentials:
    """Certificates with the right common names from a CA nobody trusts."""
    return make_credentials(tmp_path_factory.mktemp("zsec") / "rogue", roles=("plant", "controller"))


def cfg_for(creds: Credentials, role: str, endpoint: str, **kw: object) -> ZenohConfig:
    return ZenohConfig(listen=[endpoint], **creds.for_role(role), **kw)  # type: ignore[arg-type]


def cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


# --- credentials --------------------------------------------------------------------------------

def test_credentials_files_modes_names_and_chain(tmp_path: Path) -> None:
    d = tmp_path / "c"
    cr = make_credentials(d, hosts=("ctrl.example", "10.1.2.3", "::1", "ctrl.example"))
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    names = sorted(p.name for p in d.iterdir())
    roles = ("controller", "plant", "observer")
    assert names == sorted(["ca.pem"] + [f"{r}.{e}" for r in roles for e in ("pem", "key")])
    for p in d.iterdir():  # no CA key: nobody can sign another certificate
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        assert "PRIVATE KEY" in p.read_text() if p.suffix == ".key" else "CERTIFICATE" in p.read_text()
    ca = cert(cr.root_ca)
    store = Store([ca])
    for role in ("controller", "plant", "observer"):
        files = cr.for_role(role)
        assert files == {"tls_root_ca": str(d / "ca.pem"), "tls_cert": str(d / f"{role}.pem"),
                         "tls_key": str(d / f"{role}.key")}
        leaf = cert(Path(files["tls_cert"]))
        assert leaf.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f"rtctrl-{role}"
        san = leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "ctrl.example"}
        assert set(san.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address("127.0.0.1"),
                                                                ipaddress.ip_address("10.1.2.3"),
                                                                ipaddress.ip_address("::1")}
        assert len(san.get_values_for_type(x509.DNSName)) == 2  # no duplicates
        assert leaf.not_valid_after_utc > ca.not_valid_before_utc
        # what a TLS peer checks: the chain to the CA, the name dialled, the server and client usages
        for name in (x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                     x509.DNSName("ctrl.example")):
            PolicyBuilder().store(store).build_server_verifier(name).verify(leaf, [])
        PolicyBuilder().store(store).build_client_verifier().verify(leaf, [])
        with pytest.raises(Exception):  # noqa: B017 - a name not in the certificate
            PolicyBuilder().store(store).build_server_verifier(x509.DNSName("other.example")).verify(leaf, [])
    with pytest.raises(ValueError, match="router"):
        cr.for_role("router")  # not made by default
    assert load_credentials(d).for_role("plant") == cr.for_role("plant")
    other = make_credentials(tmp_path / "other", roles=("plant",))
    with pytest.raises(Exception):  # noqa: B017 - another CA's certificate does not chain to ours
        PolicyBuilder().store(store).build_client_verifier().verify(cert(other.certs["plant"][0]), [])


def test_credentials_bad_arguments(tmp_path: Path) -> None:
    for kw, msg in (({"roles": ("pilot",)}, "unknown role"), ({"roles": ("plant", "plant")}, "distinct"),
                    ({"roles": ()}, "distinct"), ({"days": 0}, "days"), ({"days": 1.5}, "days"),
                    ({"hosts": ("a b",)}, "host"), ({"hosts": ("",)}, "host"), ({"hosts": ("héllo.example",)}, "host"),
                    ({"hosts": ("*.example",)}, "host"), ({"hosts": ("a..b",)}, "host")):
        with pytest.raises(ValueError, match=msg):
            make_credentials(tmp_path / "x", **kw)  # type: ignore[arg-type]
    make_credentials(tmp_path / "y", roles=("plant",))
    with pytest.raises(FileExistsError):  # never over existing files
        make_credentials(tmp_path / "y", roles=("plant",))
    with pytest.raises(ValueError, match="rt-ctrl certs"):
        load_credentials(tmp_path / "nothing")


def test_certs_command_refuses_a_used_directory_unless_forced(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    files = write_certs_command(out, force=False, days=30, hosts=["ctrl.example"])
    assert [p.name for p in files] == ["ca.pem"] + [f"{r}.{e}" for r in ROLES for e in ("pem", "key")]
    assert all(p.exists() for p in files)
    leaf = cert(out / "plant.pem")
    assert 29 <= (leaf.not_valid_after_utc - leaf.not_valid_before_utc).days <= 30
    first_ca = (out / "ca.pem").read_bytes()
    with pytest.raises(ValueError, match="--force") as e:
        write_certs_command(out, force=False, days=30)
    assert "\n" not in str(e.value)
    again = write_certs_command(out, force=True, days=30)
    assert len(again) == len(files) and (out / "ca.pem").read_bytes() != first_ca
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="other files"):
        write_certs_command(out, force=True, days=30)
    assert (out / "notes.txt").read_text() == "mine" and (out / "ca.pem").exists()
    empty = tmp_path / "empty"
    empty.mkdir(mode=0o755)
    write_certs_command(empty, force=False, days=1)
    assert stat.S_IMODE(empty.stat().st_mode) == 0o700
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        write_certs_command(tmp_path / "file", force=True, days=1)
    (tmp_path / "link").symlink_to(empty)
    with pytest.raises(ValueError, match="symbolic link"):
        write_certs_command(tmp_path / "link", force=True, days=1)
    with pytest.raises(ValueError, match="symbolic link"):
        make_credentials(tmp_path / "link")


def test_acl_grants_each_key_to_one_role() -> None:
    acl = acl_config("r2")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["plant"] == ["rtctrl-plant"] and subjects["controller"] == ["rtctrl-controller"]
    granted = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}
    assert "router" not in granted

    def who(flow: str, message: str, key: str) -> set[str]:
        ids = {i for i, r in rules.items() if flow in r["flows"] and message in r["messages"] and key in r["key_exprs"]}
        return {s for s, g in granted.items() if g & ids}

    for message in ("put", "delete"):
        assert who("ingress", message, "rt/r2/state") == {"plant"}
        assert who("ingress", message, "rt/r2/cmd") == {"controller"}
        assert who("egress", message, "rt/r2/state") == {"controller"}
        assert who("egress", message, "rt/r2/cmd") == {"plant"}
        assert who("ingress", message, "rt/r2/telemetry") == {"controller"}
        assert who("egress", message, "rt/r2/event") == {"plant", "controller", "observer"}
    assert who("ingress", "declare_subscriber", "rt/r2/state") == {"controller"}
    assert who("ingress", "declare_subscriber", "rt/r2/cmd") == {"plant"}
    assert who("ingress", "query", "rt/r2/state") == set()
    assert who("ingress", "query", "rt/r2/config") == {"observer"}
    assert who("ingress", "reply", "rt/r2/config") == {"controller"}
    assert who("ingress", "declare_queryable", "rt/r2/config") == {"controller"}
    routed = acl_config("r2", trust_router=True)
    assert {p["subjects"][0]: set(p["rules"]) for p in routed["policies"]}["router"] == set(rules)


# --- configuration ------------------------------------------------------------------------------

def test_config_needs_credentials_or_auth_none(creds: Credentials) -> None:
    cfg = load_config("paper-case1")
    with pytest.raises(ValueError) as e:
        ZenohConfig.from_config(cfg)
    assert str(e.value) == NO_CREDENTIALS and "rt-ctrl certs DIR" in NO_CREDENTIALS and "\n" not in NO_CREDENTIALS
    plain = ZenohConfig.from_config(cfg.with_values({"bus.zenoh.auth": "none"}))
    assert not plain.authenticated and plain.link_endpoints("plant") == ([], ["tcp/127.0.0.1:7447"])
    assert "access_control" not in plain.zenoh_values("controller")
    files = creds.for_role("controller")
    z = ZenohConfig.from_config(cfg.with_values({f"bus.zenoh.{k}": v for k, v in files.items()}))
    assert z.authenticated
    assert z.link_endpoints("controller") == (["tls/127.0.0.1:7447"], [])
    assert z.link_endpoints("plant") == ([], ["tls/127.0.0.1:7447"])
    conf = z.zenoh_config("controller")
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == files["tls_root_ca"] and tls["enable_mtls"] is True
    assert tls["listen_certificate"] == tls["connect_certificate"] == files["tls_cert"]
    assert tls["listen_private_key"] == tls["connect_private_key"] == files["tls_key"]
    assert tls["verify_name_on_connect"] is True
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/127.0.0.1:7447"]
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} >= {"plant", "controller", "observer"}
    client = ZenohConfig(mode="client", listen=[], connect=["tcp/10.0.0.2:7447"], **files)
    routed = json.loads(client.zenoh_values("controller")["access_control"])
    assert any(p["subjects"] == ["router"] for p in routed["policies"])
    own = json.loads(client.zenoh_values("router")["access_control"])
    assert not any(p["subjects"] == ["router"] for p in own["policies"])


def test_config_errors_with_credentials(creds: Credentials) -> None:
    files = creds.for_role("plant")
    for kw, msg in (({"tls_root_ca": ""}, "tls_root_ca"), ({"listen": ["udp/127.0.0.1:9"]}, "tls/"),
                    ({"connect": ["ws/127.0.0.1:9"]}, "tls/"), ({"auth": "maybe"}, "auth")):
        with pytest.raises(ValueError, match=msg):
            ZenohConfig(**{**files, **kw}).validate()  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="auth"):
        ZenohConfig.from_section({"auth": "tls"})
    ZenohConfig(auth="none", listen=["udp/127.0.0.1:9"], **files).validate()  # none: as configured


# --- real sessions ------------------------------------------------------------------------------

def spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, PEER, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def last_json(proc: subprocess.Popen, timeout: float = 30.0) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_attackers_from_other_processes_get_nothing_through(creds: Credentials, rogue: Credentials) -> None:
    port = free_port()
    tls_ep, tcp_ep = f"tls/127.0.0.1:{port}", f"tcp/127.0.0.1:{port}"
    ca = str(creds.root_ca)
    attackers = {  # name: (endpoint, CA, certificate, key)
        "no certificate": (tls_ep, ca, "-", "-"),
        "plain tcp": (tcp_ep, "-", "-", "-"),
        "another CA's rtctrl-plant": (tls_ep, ca, *map(str, rogue.certs["plant"])),
        "observer certificate": (tls_ep, ca, *map(str, creds.certs["observer"])),
        "controller certificate": (tls_ep, ca, *map(str, creds.certs["controller"])),
    }
    # the controller listens on tcp/…, used as tls/… with credentials
    with open_controller(cfg_for(creds, "controller", tcp_ep), N, stale_ns=10**9) as ctrl:
        plant = spawn("plant", tcp_ep, "arm", str(N), str(creds.directory), "plant")
        procs: dict[str, subprocess.Popen] = {}
        try:
            state, cmd = StateMsg(N), CmdMsg(N)
            assert ctrl.wait_state(state, 15.0) and state.seq == 0
            rounds = 0

            def round_trip(stop: bool = False) -> None:
                nonlocal rounds
                cmd.seq += 1
                cmd.state_seq, cmd.tau[:], cmd.flags = state.seq, [cmd.seq % 500, -(cmd.seq % 7)], 4 if stop else 0
                ctrl.send_cmd(cmd)
                if not ctrl.wait_state(state, 5.0):
                    plant.kill()
                    raise AssertionError(f"no state after command {cmd.seq}: plant {plant.communicate()}, "
                                         f"controller {ctrl.counters.as_dict()}")
                assert state.cmd_seq == cmd.seq and state.q.tolist() == cmd.tau.tolist()
                rounds += 1

            for _ in range(10):
                round_trip()
            procs = {name: spawn("forge", ep, "arm", str(N), c, k, key, "1.5") for name, (ep, c, k, key) in
                     attackers.items()}
            while any(p.poll() is None for p in procs.values()) or rounds < 50:
                round_trip()
            results = {name: last_json(p) for name, p in procs.items()}
            links = {str(link.auth_identifier) for link in ctrl.session.info.links()}
            round_trip(stop=True)
            plant_counts = last_json(plant)
        finally:
            for p in [plant, *procs.values()]:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        print("attackers:", results)
        for name in ("no certificate", "plain tcp", "another CA's rtctrl-plant"):
            assert results[name]["peers"] == 0 and results[name]["put"] > 100, name  # never connected
        for name in ("observer certificate", "controller certificate"):
            assert results[name]["peers"] == 1 and results[name]["put"] > 100, name  # connected, then denied
        assert "rtctrl-plant" in links
        c = ctrl.counters
        assert c.accepted == rounds + 1 and c.total_rejected() == 0 and c.foreign == 0 and c.seq_gaps == 0
        assert plant_counts["accepted"] == rounds
        assert sum(v for k, v in plant_counts.items() if k != "accepted") == 0


def test_client_mode_through_an_authenticated_router(creds: Credentials, tmp_path: Path) -> None:
    rc = make_credentials(tmp_path / "router", roles=("router",))
    ep = f"tcp/127.0.0.1:{free_port()}"
    # one CA for all: the router's files from a second CA would not be trusted by the clients
    assert rc.root_ca.read_bytes() != creds.root_ca.read_bytes()
    with pytest.raises(Exception):  # noqa: B017 - the clients do not trust another CA's router
        _routed_pair(creds, rc, ep, timeout=1.0)
    both = make_credentials(tmp_path / "all", roles=("controller", "plant", "observer", "router"))
    _routed_pair(both, both, f"tcp/127.0.0.1:{free_port()}", timeout=5.0)


def _routed_pair(creds: Credentials, router_creds: Credentials, ep: str, timeout: float) -> None:
    base = ZenohConfig(**router_creds.for_role("router"))
    router = open_router([ep], base=base)
    try:
        client = {"mode": "client", "listen": [], "connect": [ep]}
        with open_controller(ZenohConfig(**client, **creds.for_role("controller")), N) as ctrl, \
                open_plant(ZenohConfig(**client, **creds.for_role("plant")), N) as plant:
            obs_files = creds.for_role("observer")
            attacker = open_session(ZenohConfig(auth="none", mode="client", listen=[], connect=[_tls(ep)],
                                                **obs_files), "observer")
            watcher = open_session(ZenohConfig(**client, **obs_files), "observer")
            try:
                if not (ctrl.wait_matching(timeout) and plant.wait_matching(timeout)):
                    raise TimeoutError("the controller and the plant never matched through the router")
                tel = watcher.declare_subscriber("rt/arm/telemetry", zenoh.handlers.FifoChannel(16))
                snoop = watcher.declare_subscriber("rt/arm/cmd", zenoh.handlers.FifoChannel(16))
                real = ctrl.session.declare_queryable("rt/arm/config", lambda q: q.reply(q.key_expr, b"toml"))
                fake = attacker.declare_queryable("rt/arm/config", lambda q: q.reply(q.key_expr, b"forged"))
                pub = ctrl.publisher("telemetry")
                deadline = time.monotonic() + 5.0
                while not pub.matching():
                    assert time.monotonic() < deadline
                    time.sleep(0.001)
                forged = StateCodec(N)
                s = StateMsg(N)
                s.seq, s.q[:] = 2**63, 100.0
                for _ in range(20):  # the observer's forgeries, on both keys
                    attacker.put("rt/arm/state", bytes(forged.encode(s)))
                    attacker.put("rt/arm/cmd", b"RTCC" + bytes(56))
                    attacker.put("rt/arm/telemetry", b"forged")
                cmd, got = CmdMsg(N), CmdMsg(N)
                cmd.seq, cmd.tau[:] = 1, [1.5, -2.5]
                ctrl.send_cmd(cmd)
                assert plant.wait_cmd(got, 5.0) and got.tau.tolist() == [1.5, -2.5]
                st, back = StateMsg(N), StateMsg(N)
                st.seq, st.q[:] = 1, [0.25, 0.5]
                plant.send_state(st)
                assert ctrl.wait_state(back, 5.0) and back.q.tolist() == [0.25, 0.5]
                pub.put(b"row")
                deadline = time.monotonic() + 5.0
                sample = None
                while sample is None and time.monotonic() < deadline:
                    sample = tel.try_recv()
                    time.sleep(0.001)
                assert sample is not None and sample.payload.to_bytes() == b"row"
                replies = [r.ok.payload.to_bytes() for r in watcher.get("rt/arm/config", timeout=2.0)
                           if r.ok is not None]
                assert replies == [b"toml"]  # the controller's config, not the attacker's
                time.sleep(0.1)
                assert tel.try_recv() is None  # the attacker's telemetry never came
                assert snoop.try_recv() is None  # an observer receives telemetry and events only
                fake.undeclare()
                real.undeclare()
                assert ctrl.counters.accepted == 1 and ctrl.counters.total_rejected() == 0
                assert ctrl.counters.foreign == 0
                assert plant.counters.accepted == 1 and plant.counters.total_rejected() == 0
                assert plant.counters.foreign == 0
            finally:
                attacker.close()
                watcher.close()
    finally:
        router.close()


def _tls(ep: str) -> str:
    return "tls/" + ep.split("/", 1)[1]


def test_a_16mb_payload_is_counted_without_a_copy(creds: Credentials) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_controller(cfg_for(creds, "controller", ep), N) as ctrl:
        # a plant gone bad holds the plant's certificate: the ACL lets it put states, the length check holds
        bad = open_session(ZenohConfig(auth="none", listen=[_tls(ep)], **creds.for_role("plant")), "plant")
        try:
            pub = bad.declare_publisher("rt/arm/state", congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10.0
            while not pub.matching_status.matching:
                assert time.monotonic() < deadline
                time.sleep(0.001)
            codec = StateCodec(N)
            s = StateMsg(N)
            big = b"RTCS" + bytes(16 * 2**20 - 4)
            out = StateMsg(N)
            for i, via in enumerate(("poll", "wait")):
                pub.put(big)
                pub.put(b"x" * (MAX_FRAME + 1))
                pub.put(bytes(codec.encode(s))[:-1])  # one byte short: copied (small), "short"
                s.seq = i
                pub.put(bytes(codec.encode(s)))
                tracemalloc.start()
                try:
                    if via == "poll":
                        deadline = time.monotonic() + 10.0
                        while not ctrl.poll_state(out):
                            assert time.monotonic() < deadline
                            time.sleep(0.001)
                    else:
                        assert ctrl.wait_state(out, 10.0)
                    peak = tracemalloc.get_traced_memory()[1]
                finally:
                    tracemalloc.stop()
                assert out.seq == i
                assert peak < 2**20, f"{via}: {peak} bytes allocated while receiving"  # 16 MB were never copied
            c = ctrl.counters
            assert c.foreign == 4 and c.rejected["short"] == 2 and c.accepted == 2, c.as_dict()
        finally:
            bad.close()


def test_unreadable_certificate_files_are_one_line(creds: Credentials, tmp_path: Path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    (tmp_path / "empty.pem").write_text("")
    for key, path, why in (("tls_cert", tmp_path / "none.pem", "No such file"), ("tls_key", fifo, "regular"),
                           ("tls_root_ca", tmp_path / "empty.pem", "empty")):
        cfg = ZenohConfig(listen=[], connect=["tcp/127.0.0.1:9"], **{**creds.for_role("plant"), key: str(path)})
        with pytest.raises(BusError, match=f"bus.zenoh.{key}: cannot read .*{why}"):
            open_session(cfg, "plant")  # a dialling session would otherwise retry for ever


def test_a_private_key_readable_by_others_is_refused(creds: Credentials, tmp_path: Path) -> None:
    key = tmp_path / "plant.key"
    key.write_bytes(Path(creds.for_role("plant")["tls_key"]).read_bytes())
    key.chmod(0o644)
    cfg = ZenohConfig(listen=[], connect=["tcp/127.0.0.1:9"], **{**creds.for_role("plant"), "tls_key": str(key)})
    with pytest.raises(BusError, match=r"bus.zenoh.tls_key: .* readable by others \(mode 0644.*chmod 600"):
        open_session(cfg, "plant")


@pytest.mark.skipif(not hasattr(os, "geteuid"), reason="POSIX modes")
def test_keys_are_private_even_with_a_permissive_umask(tmp_path: Path) -> None:
    old = os.umask(0)
    try:
        cr = make_credentials(tmp_path / "u", roles=("plant",))
    finally:
        os.umask(old)
    assert stat.S_IMODE(cr.directory.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in cr.files())
