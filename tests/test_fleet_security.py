"""A fleet's Zenoh security: per-robot certificates, the fleet's ACL on its routers, real sessions under attack.

Every node is a process of its own (this file run as a script: `node`, driven by one JSON command a line on
stdin, one JSON answer a line on stdout), on loopback: two authenticated routers (the second dials the
first), robot A's and B's plants and controllers in client mode with their own certificates from one
`make_credentials(..., robots=["A", "B"])`, an observer, and an attacker holding stolen certificates with a
raw Zenoh configuration (no access control of its own). Then the same attack on a plain bus (`auth = "none"`),
where only the frame checks (each robot its own bus.run_id) keep B's plant from A's commands.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from _hostnet import free_port
from _procs import REPO, python_env

from rt_link.base import CmdMsg, FramePolicy, StateMsg
from rt_link.codec import CmdCodec, FrameChecker, Receiver, StateCodec
from rt_link.zenoh_config import ZenohConfig
from rt_link.zenoh_security import (
    Credentials,
    acl_config,
    cert_common_name,
    fleet_acl,
    load_credentials,
    make_credentials,
    write_certs_command,
)

N_JOINTS = 2
N_ATTACK = 200  # frames per attacked key, put at 1 kHz
N_MARK = 20  # a robot's own frames after an attack: once they are in, the attack's would be too
RUN = {"A": 0xA1A1, "B": 0xB2B2}  # each robot's bus.run_id
CACHE, EARLY, LATE = 50, 80, 20  # telemetry: the publisher's cache, rows put before the observer joins, after
N_PROBE = 40  # frames or rows per wildcard / @adv key expression and per forged recorder key, at 1 kHz
# A's controller certificate, for B's plant: key expressions that intersect rt/B/cmd (the first N_WILD_CMD: on a
# plain bus B's plant gets them), and @adv keys under B's (which B's plant never subscribes to)
WILD = ("rt/*/cmd", "rt/**", "rt/B/*", "rt/B/cmd/@adv/x", "rt/B/telemetry/@adv/x")
N_WILD_CMD = 3
RECORDED = ("telemetry", "event", "config")  # robot A's keys a recorder subscribes to; only A's controller puts
FORGED, REAL = 10**6, 1000  # the first row of the observer's forged puts on them, of A's controller's real ones


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Credentials:
    return make_credentials(tmp_path_factory.mktemp("fleet") / "creds", robots=["A", "B"])


def _cn(path: Path) -> str:
    return cert_common_name(path)


# --- credentials --------------------------------------------------------------------------------

def test_fleet_credentials_names_files_and_modes(fleet: Credentials) -> None:
    d = fleet.directory
    stems = ["observer", "router", "A-controller", "A-plant", "B-controller", "B-plant"]
    names = ["ca.pem"] + [f"{s}.{e}" for s in stems for e in ("pem", "key")]
    assert sorted(p.name for p in d.iterdir()) == sorted(names)
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in d.iterdir())
    assert fleet.robots == ("A", "B") and [p.name for p in fleet.files()][:1] == ["ca.pem"]
    for robot in ("A", "B"):
        for role in ("controller", "plant"):
            files = fleet.for_role(role, robot)
            stem = d / f"{robot}-{role}"
            assert (files["tls_cert"], files["tls_key"]) == (f"{stem}.pem", f"{stem}.key")
            assert _cn(Path(files["tls_cert"])) == f"rtctrl-{robot}-{role}"
        assert fleet.for_role("observer", robot) == fleet.for_role("observer")  # shared by the fleet
    assert _cn(d / "observer.pem") == "rtctrl-observer" and _cn(d / "router.pem") == "rtctrl-router"
    with pytest.raises(ValueError, match="robot 'C'"):
        fleet.for_role("plant", "C")
    with pytest.raises(ValueError, match="role 'plant'"):
        fleet.for_role("plant")  # no single-robot plant in a fleet's set
    loaded = load_credentials(d)
    assert loaded.robots == ("A", "B") and loaded.certs == fleet.certs
    assert _cn(d / "nothing.pem") == ""


def test_fleet_robot_names_are_checked(tmp_path: Path) -> None:
    for robots, msg in ((["A", "A"], "twice"), (["arm", "ARM"], "case"), ([""], "robot name"), (["a/b"], "robot name"),
                        (["a b"], "robot name"), (["*"], "robot name"), (["x" * 65], "robot name")):
        with pytest.raises(ValueError, match=msg):
            make_credentials(tmp_path / "x", robots=robots)
    assert not (tmp_path / "x").exists()  # refused before anything is written
    one = make_credentials(tmp_path / "dash", robots=["a-plant", "a"])  # suffixes cannot make names collide
    assert {_cn(c) for c, _ in one.certs.values()} >= {"rtctrl-a-plant-plant", "rtctrl-a-plant", "rtctrl-a-controller"}
    assert load_credentials(tmp_path / "dash").robots == ("a", "a-plant")
    single = make_credentials(tmp_path / "single")  # without robots: as before fleets
    assert sorted(single.certs) == ["controller", "observer", "plant"] and single.robots == ()
    out = tmp_path / "certs"
    files = write_certs_command(out, days=2, robots=["A", "B"])
    assert {p.name for p in files} == {p.name for p in out.iterdir()} and len(files) == 13
    with pytest.raises(ValueError, match="--force"):
        write_certs_command(out, days=2, robots=["C"])
    again = write_certs_command(out, force=True, days=2, robots=["C"])  # the old robots' files go too
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in again)
    assert load_credentials(out).robots == ("C",)
    with pytest.raises(ValueError, match="certs: robot"):
        write_certs_command(tmp_path / "bad", robots=["a/b"])


# --- the access control -------------------------------------------------------------------------

def _who(acl: dict[str, Any], flow: str, message: str, key: str) -> set[str]:
    """The common names the ACL lets send (ingress) or receive (egress) this message on this exact key."""
    rules = {r["id"]: r for r in acl["rules"]}
    ids = {i for i, r in rules.items() if flow in r["flows"] and message in r["messages"] and key in r["key_exprs"]}
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    return {cn for p in acl["policies"] if ids & set(p["rules"]) for s in p["subjects"] for cn in names[s]}


def test_fleet_acl_grants_each_robot_its_own_keys() -> None:
    acl = fleet_acl(["A", "B"])
    assert acl["default_permission"] == "deny" and all(r["permission"] == "allow" for r in acl["rules"])
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids)) and len({s["id"] for s in acl["subjects"]}) == len(acl["subjects"])
    router = "rtctrl-router"
    for r, other in (("A", "B"), ("B", "A")):
        ctrl, plant = f"rtctrl-{r}-controller", f"rtctrl-{r}-plant"
        assert _who(acl, "ingress", "put", f"rt/{r}/cmd") == {ctrl, router}
        assert _who(acl, "ingress", "put", f"rt/{r}/state") == {plant, router}
        assert _who(acl, "egress", "put", f"rt/{r}/cmd") == {plant, router}
        assert _who(acl, "egress", "put", f"rt/{r}/state") == {ctrl, router}
        assert _who(acl, "egress", "put", f"rt/{r}/telemetry") == {ctrl, plant, "rtctrl-observer", router}
        assert _who(acl, "ingress", "query", f"rt/{r}/config") == {"rtctrl-observer", router}
        assert f"rtctrl-{other}-controller" not in _who(acl, "ingress", "put", f"rt/{r}/cmd")
        assert "rtctrl-observer" not in _who(acl, "ingress", "put", f"rt/{r}/cmd")
        adv = [k for rule in acl["rules"] for k in rule["key_exprs"] if "@adv" in k]
        assert f"rt/{r}/telemetry/@adv/**" in adv and f"rt/{r}/event/@adv/**" in adv
        assert not any(k.startswith((f"rt/{r}/cmd", f"rt/{r}/state")) for k in adv)
    assert _who(acl, "ingress", "put", "rt/C/cmd") == set()
    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(acl))  # valid for Zenoh
    assert not any(p["subjects"] == ["router"] for p in fleet_acl(["A"], trust_router=False)["policies"])
    with pytest.raises(ValueError, match="twice"):
        fleet_acl(["A", "A"])


def test_a_node_finds_its_names_in_its_own_certificate(fleet: Credentials) -> None:
    ep = ["tls/127.0.0.1:9"]
    client = {"mode": "client", "listen": [], "connect": ep}
    ctrl = ZenohConfig(robot="A", **client, **fleet.for_role("controller", "A"))
    own = json.loads(ctrl.zenoh_values("controller")["access_control"])
    assert own == acl_config("A", trust_router=True, per_robot=True)
    assert {s["cert_common_names"][0] for s in own["subjects"]} == {"rtctrl-A-controller", "rtctrl-A-plant",
                                                                   "rtctrl-observer", "rtctrl-router"}
    with pytest.raises(ValueError, match="robot 'A'.*bus.robot = 'B'"):
        ZenohConfig(robot="B", **client, **fleet.for_role("controller", "A")).zenoh_values("controller")
    obs = ZenohConfig(fleet=["A", "B"], **client, **fleet.for_role("observer"))
    assert json.loads(obs.zenoh_values("observer")["access_control"]) == fleet_acl(["A", "B"])
    router = ZenohConfig(listen=ep, fleet=["A", "B"], **fleet.for_role("router"))
    assert json.loads(router.zenoh_values("router")["access_control"]) == fleet_acl(["A", "B"])
    assert json.loads(ZenohConfig(listen=ep, **fleet.for_role("router")).zenoh_values("router")["access_control"]) \
        == acl_config("arm")  # no fleet: the single robot's, as before
    for cfg in (ctrl, obs, router):
        cfg.zenoh_config("router" if cfg is router else "controller")  # every value valid JSON5 for Zenoh
    with pytest.raises(ValueError, match="unknown key"):
        ZenohConfig.from_section({"fleet": ["A"]})  # set by the CLI, not a [bus.zenoh] key
    with pytest.raises(ValueError, match="robot name"):
        ZenohConfig(fleet=["a/b"]).validate()


# --- real sessions ------------------------------------------------------------------------------

class Node:
    """A node process (this file's `node` mode): send one command, read one JSON answer."""

    def __init__(self, name: str) -> None:
        self.name = name
        env = python_env()
        env["PYTHONPATH"] = os.pathsep.join((str(REPO / "tools"), str(REPO / "tests"), env["PYTHONPATH"]))
        self.proc = subprocess.Popen([sys.executable, __file__, "node"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, bufsize=1, env=env)

    def __call__(self, op: str, **kw: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            self.proc.kill()
            raise AssertionError(f"{self.name}: {op} {kw}: no answer; stderr: {self.proc.communicate()[1][-2000:]}")
        out = json.loads(line)
        assert "error" not in out, f"{self.name}: {op} {kw}: {out['error']}"
        return out

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate()


def test_fleet_routers_keep_each_robots_commands_to_its_own_plant(fleet: Credentials) -> None:
    ep1, ep2 = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    plain = f"tcp/127.0.0.1:{free_port()}"
    names = ("r1", "r2", "plant-A", "plant-B", "ctrl-A", "ctrl-B", "observer", "attacker")
    nodes = {n: Node(n) for n in names}
    r1, r2, pa, pb, ca, cb, obs, atk = (nodes[n] for n in names)

    def client(ep: str, robot: str = "arm", **kw: Any) -> dict[str, Any]:
        return {"mode": "client", "listen": [], "connect": [ep], "robot": robot, **kw}

    def stolen(ep: str, role: str, robot: str | None = None) -> dict[str, Any]:
        return {"auth": "none", **client(ep), **fleet.for_role(role, robot)}  # the files, no ACL of its own

    def mark(node: Node, session: str, robot: str, seq0: int, what: str = "cmd") -> None:
        node("put", session=session, key=f"rt/{robot}/{what}", frame=what, run_id=RUN[robot], n=N_MARK, seq0=seq0,
             tag=-1.0)

    def put_wild(session: str, seq0: int) -> list[int]:  # B's run id: frames B's plant accepts if delivered
        return [atk("put", session=session, key=key, frame="cmd", run_id=RUN["B"], n=N_PROBE, seq0=seq0 + i * N_PROBE,
                    tag=10.0 + i)["put"] for i, key in enumerate(WILD)]

    def got_wild(put: list[int], got: dict[str, Any]) -> dict[str, tuple[int, int]]:  # key: (attempted, accepted)
        return {key: (put[i], got["tags"].get(str(10.0 + i), 0)) for i, key in enumerate(WILD)}

    try:
        router_files = fleet.for_role("router")
        r1("open", name="s", role="router", cfg={"listen": [ep1], "fleet": ["A", "B"], **router_files})
        r2("open", name="s", role="router", cfg={"listen": [ep2], "connect": [ep1], "fleet": ["A", "B"],
                                                 **router_files})
        for robot, plant, ctrl in (("A", pa, ca), ("B", pb, cb)):
            plant("open", name="s", role="plant", cfg=client(ep1, robot, **fleet.for_role("plant", robot)))
            plant("sub", session="s", key=f"rt/{robot}/cmd", frame="cmd", run_id=RUN[robot])
            ctrl("open", name="s", role="controller", cfg=client(ep1, robot, **fleet.for_role("controller", robot)))
            ctrl("sub", session="s", key=f"rt/{robot}/state", frame="state", run_id=RUN[robot])
            ctrl("adv_pub", session="s", key=f"rt/{robot}/telemetry", cache=CACHE)
        obs("open", name="s", role="observer", cfg=client(ep1, fleet=["A", "B"], **fleet.for_role("observer")))
        for robot, plant, ctrl in (("A", pa, ca), ("B", pb, cb)):
            assert ctrl("match", session="s", key=f"rt/{robot}/cmd")["matching"], robot
            assert plant("match", session="s", key=f"rt/{robot}/state")["matching"], robot
            ctrl("put", session="s", key=f"rt/{robot}/telemetry", n=EARLY, seq0=0)

        # telemetry: a late observer gets the publisher's cache (zenoh.ext through the ACL), then the live rows
        for robot in ("A", "B"):
            obs("adv_sub", session="s", key=f"rt/{robot}/telemetry")
        for robot in ("A", "B"):
            obs("count", key=f"rt/{robot}/telemetry", until=CACHE)  # the history first
        for robot, ctrl in (("A", ca), ("B", cb)):
            ctrl("put", session="s", key=f"rt/{robot}/telemetry", n=LATE, seq0=EARLY)
        for robot in ("A", "B"):
            got = obs("count", key=f"rt/{robot}/telemetry", until=CACHE + LATE)["seqs"]
            assert got == list(range(EARLY - CACHE, EARLY + LATE)), (robot, got[:5], len(got))

        # a second observer, as the fleet recorder: plain subscribers on A's recorded keys
        obs("open", name="rec", role="observer", cfg=client(ep1, fleet=["A", "B"], **fleet.for_role("observer")))
        for what in RECORDED:
            obs("sub", session="rec", key=f"rt/A/{what}")

        # A's controller certificate, stolen: commands for B on the first router, then on the second; exact keys,
        # then wildcards and @adv keys with B's run id (frames B's plant would accept, were they delivered)
        results: dict[str, dict[str, int]] = {}
        wild: dict[str, dict[str, tuple[int, int]]] = {}
        seq = {"A": 0, "B": 0}
        for hop, ep in (("router 1", ep1), ("router 2 (-> router 1)", ep2)):
            atk("open", name=hop, role="controller", cfg=stolen(ep, "controller", "A"))
            assert atk("match", session=hop, key="rt/A/cmd")["matching"], hop
            put = {}
            for robot in ("B", "A"):  # valid frames of A's run, tagged for counting
                put[robot] = atk("put", session=hop, key=f"rt/{robot}/cmd", frame="cmd", run_id=RUN["A"],
                                 n=N_ATTACK, seq0=seq[robot] + 1, tag=1.0)["put"]
            seq["A"] += N_ATTACK
            wild_put = put_wild(hop, seq["B"] + 1)
            seq["B"] += len(WILD) * N_PROBE
            for robot, ctrl in (("A", ca), ("B", cb)):
                mark(ctrl, "s", robot, seq[robot] + 1)
                seq[robot] += N_MARK
            got_a = pa("count", key="rt/A/cmd", until_tag=-1.0, until=N_MARK)
            got_b = pb("count", key="rt/B/cmd", until_tag=-1.0, until=N_MARK)
            wild[hop] = got_wild(wild_put, got_b)
            results[hop] = {"attempted B": put["B"], "accepted by B": got_b["tags"].get("1.0", 0),
                            "received by B": got_b["frames"] - N_MARK, "attempted A": put["A"],
                            "accepted by A": got_a["tags"].get("1.0", 0)}
            print(f"A's controller certificate via {hop}: attempted {put['B']}, accepted "
                  f"{results[hop]['accepted by B']} by B's plant ({results[hop]['received by B']} received); "
                  f"A's plant accepted {results[hop]['accepted by A']} of {put['A']}")
            print(f"  wildcards and @adv keys (attempted, accepted by B's plant): {wild[hop]}")
        # B's plant certificate may not put A's states; the observer's may put no commands
        atk("open", name="b-plant", role="plant", cfg=stolen(ep1, "plant", "B"))
        states = atk("put", session="b-plant", key="rt/A/state", frame="state", run_id=RUN["A"], n=N_ATTACK, seq0=1,
                     tag=1.0)["put"]
        atk("open", name="obs", role="observer", cfg=stolen(ep1, "observer"))
        obs_cmds = {robot: atk("put", session="obs", key=f"rt/{robot}/cmd", frame="cmd", run_id=RUN[robot], n=N_ATTACK,
                               seq0=seq[robot] + 1, tag=2.0)["put"] for robot in ("A", "B")}
        # the observer's certificate forges a recorder's input; A's controller then puts the real rows
        forged = {what: atk("put", session="obs", key=f"rt/A/{what}", n=N_PROBE, seq0=FORGED)["put"]
                  for what in RECORDED}
        for what in RECORDED[1:]:  # the telemetry publisher already matches the first observer
            assert ca("match", session="s", key=f"rt/A/{what}")["matching"], what
        for what in RECORDED:
            ca("put", session="s", key=f"rt/A/{what}", n=N_PROBE, seq0=REAL)
        recorded = {what: obs("count", session="rec", key=f"rt/A/{what}", until=N_PROBE)["seqs"] for what in RECORDED}
        print("observer's certificate on A's recorded keys: " + ", ".join(
            f"{what} attempted {forged[what]}, received {sum(s >= FORGED for s in recorded[what])} (A's controller's "
            f"{sum(s < FORGED for s in recorded[what])} of {N_PROBE})" for what in RECORDED))
        mark(pa, "s", "A", 1, what="state")
        for robot, ctrl in (("A", ca), ("B", cb)):
            mark(ctrl, "s", robot, seq[robot] + 1)
        got_state = ca("count", key="rt/A/state", until_tag=-1.0, until=N_MARK)
        got_a = pa("count", key="rt/A/cmd", until_tag=-1.0, until=N_MARK)
        got_b = pb("count", key="rt/B/cmd", until_tag=-1.0, until=N_MARK)
        print(f"B's plant certificate, states for A: attempted {states}, accepted {got_state['tags'].get('1.0', 0)}; "
              f"observer's certificate, commands: attempted {sum(obs_cmds.values())}, accepted "
              f"{got_a['tags'].get('2.0', 0) + got_b['tags'].get('2.0', 0)}")

        # the same attack on a plain bus: the frames arrive, B's frame checks refuse them by run id
        r1("open", name="plain", role="router", cfg={"listen": [plain], "auth": "none"})
        for robot, plant, ctrl in (("A", pa, ca), ("B", pb, cb)):
            plant("open", name="plain", role="plant", cfg=client(plain, robot, auth="none"))
            plant("sub", session="plain", key=f"rt/{robot}/cmd", frame="cmd", run_id=RUN[robot])
            ctrl("open", name="plain", role="controller", cfg=client(plain, robot, auth="none"))
        atk("open", name="plain", role="controller", cfg=client(plain, auth="none"))
        for robot in ("A", "B"):
            assert atk("match", session="plain", key=f"rt/{robot}/cmd")["matching"], robot
        plain_put = {robot: atk("put", session="plain", key=f"rt/{robot}/cmd", frame="cmd", run_id=RUN["A"],
                                n=N_ATTACK, seq0=1, tag=1.0)["put"] for robot in ("B", "A")}
        plain_wild_put = put_wild("plain", 1)
        mark(ca, "plain", "A", N_ATTACK + 1)
        mark(cb, "plain", "B", len(WILD) * N_PROBE + 1)
        plain_a = pa("count", key="rt/A/cmd", session="plain", until_tag=-1.0, until=N_MARK)
        plain_b = pb("count", key="rt/B/cmd", session="plain", until_tag=-1.0, until=N_MARK)
        plain_wild = got_wild(plain_wild_put, plain_b)
        plain_recv = plain_b["frames"] - N_MARK - sum(accepted for _, accepted in plain_wild.values())
        print(f"plain bus, A's frames on rt/B/cmd: attempted {plain_put['B']}, received {plain_recv}, "
              f"accepted {plain_b['tags'].get('1.0', 0)}, foreign (run id) {plain_b['counters']['foreign']}")
        print(f"plain bus, wildcards and @adv keys with B's run id (attempted, accepted by B's plant): {plain_wild}")
    finally:
        for n in nodes.values():
            n.stop()

    for hop, r in results.items():
        assert r["attempted B"] == r["attempted A"] == N_ATTACK, (hop, r)
        assert r["accepted by B"] == 0 and r["received by B"] == 0, (hop, r)  # the ACL: nothing reached B
        assert r["accepted by A"] == N_ATTACK, (hop, r)  # the same certificate's frames for A went through
        assert wild[hop] == {key: (N_PROBE, 0) for key in WILD}, (hop, wild[hop])  # nor any wildcard's (received 0)
    for what in RECORDED:  # the recorder got A's controller's rows and none of the observer's
        assert forged[what] == N_PROBE and recorded[what] == list(range(REAL, REAL + N_PROBE)), (what, recorded[what])
    assert states == N_ATTACK and got_state["frames"] == N_MARK and got_state["tags"] == {"-1.0": N_MARK}
    assert obs_cmds == {"A": N_ATTACK, "B": N_ATTACK}
    for got in (got_a, got_b):
        assert got["frames"] == N_MARK and got["tags"] == {"-1.0": N_MARK}, got
    assert plain_put == {"A": N_ATTACK, "B": N_ATTACK}
    n_wild = N_WILD_CMD * N_PROBE  # the wildcards' frames do reach B's plant where nothing stops them
    assert plain_wild == {key: (N_PROBE, N_PROBE if i < N_WILD_CMD else 0) for i, key in enumerate(WILD)}, plain_wild
    assert plain_b["frames"] == N_ATTACK + N_MARK + n_wild and plain_b["counters"]["foreign"] == N_ATTACK, plain_b
    assert plain_b["tags"]["-1.0"] == N_MARK and plain_b["counters"]["accepted"] == N_MARK + n_wild
    assert plain_a["tags"] == {"1.0": N_ATTACK, "-1.0": N_MARK}  # A's plant cannot tell: same run, same keys


# --- the node process ---------------------------------------------------------------------------

def _node() -> int:
    """Serve commands (JSON lines on stdin) until stdin closes; answer each with one JSON line."""
    from zenoh import ext

    from rt_link.zenoh_bus import open_session

    sessions: dict[str, Any] = {}
    pubs: dict[tuple[str, str], Any] = {}
    subs: dict[tuple[str, str], tuple[Any, Receiver | None, list[Any]]] = {}
    keep: list[Any] = []

    def frame_codec(what: str, run_id: int) -> StateCodec | CmdCodec:
        policy = FramePolicy(run_id=run_id)
        return StateCodec(N_JOINTS, policy) if what == "state" else CmdCodec(N_JOINTS, policy)

    def wait(ok: Any, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while not ok():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)
        return True

    def op_open(name: str, role: str, cfg: dict[str, Any]) -> dict[str, Any]:
        sessions[name] = open_session(ZenohConfig(**cfg), role)
        return {}

    def op_sub(session: str, key: str, frame: str | None = None, run_id: int = 0) -> dict[str, Any]:
        if frame is None:  # rows (b"%d"), as op_adv_sub's without history
            seen: list[Any] = []
            keep.append(sessions[session].declare_subscriber(key, lambda s: seen.append(int(s.payload.to_bytes()))))
            subs[(session, key)] = (None, None, seen)
            return {}
        rx = Receiver(frame_codec(frame, run_id), FrameChecker(N_JOINTS, policy=FramePolicy(run_id=run_id)))
        subs[(session, key)] = (sessions[session].declare_subscriber(key, zenoh.handlers.FifoChannel(100_000)), rx,
                                [])
        return {}

    def op_adv_pub(session: str, key: str, cache: int) -> dict[str, Any]:
        pubs[(session, key)] = ext.declare_advanced_publisher(
            sessions[session], key, cache=ext.CacheConfig(cache), publisher_detection=True,
            sample_miss_detection=ext.MissDetectionConfig(heartbeat=0.5))
        return {}

    def op_adv_sub(session: str, key: str) -> dict[str, Any]:
        seen: list[Any] = []
        keep.append(ext.declare_advanced_subscriber(
            sessions[session], key, lambda s: seen.append(int(s.payload.to_bytes())),
            history=ext.HistoryConfig(detect_late_publishers=True), recovery=ext.RecoveryConfig(heartbeat=True),
            subscriber_detection=True))
        subs[(session, key)] = (None, None, seen)
        return {}

    def op_match(session: str, key: str) -> dict[str, Any]:
        pub = pubs.get((session, key)) or pubs.setdefault((session, key), sessions[session].declare_publisher(key))
        return {"matching": wait(lambda: bool(pub.matching_status.matching))}

    def op_put(session: str, key: str, n: int, seq0: int, frame: str | None = None, run_id: int = 0,
               tag: float = 0.0) -> dict[str, Any]:
        pub = pubs.get((session, key)) or pubs.setdefault((session, key), sessions[session].declare_publisher(key))
        codec = frame_codec(frame, run_id) if frame else None
        msg = StateMsg(N_JOINTS) if frame == "state" else CmdMsg(N_JOINTS)
        put = 0
        t0 = time.monotonic()
        for i in range(n):
            if codec is None:
                pub.put(b"%d" % (seq0 + i))
            else:
                msg.seq, msg.stamp_ns = seq0 + i, time.monotonic_ns()
                (msg.q if frame == "state" else msg.tau)[:] = tag
                pub.put(bytes(codec.encode(msg)))  # type: ignore[arg-type]
            put += 1
            while time.monotonic() < t0 + (i + 1) * 1e-3:  # 1 kHz
                time.sleep(0.0002)
        return {"put": put}

    def op_count(key: str, until: int, session: str = "s", until_tag: float | None = None) -> dict[str, Any]:
        sub, rx, seen = subs[(session, key)]
        before = seen[0] if sub is not None and seen else {}
        tags: dict[str, int] = {}
        msg = StateMsg(N_JOINTS) if key.endswith("/state") else CmdMsg(N_JOINTS)
        frames = [0]

        def drain() -> bool:
            if sub is None:
                return len(seen) >= until
            while (sample := sub.try_recv()) is not None:
                frames[0] += 1
                if rx.feed(sample.payload.to_bytes(), msg):  # type: ignore[union-attr]
                    tag = str(float((msg.q if isinstance(msg, StateMsg) else msg.tau)[0]))
                    tags[tag] = tags.get(tag, 0) + 1
            return tags.get(str(until_tag), 0) >= until

        wait(drain)
        if sub is None:
            return {"seqs": list(seen)}
        now = rx.counters.as_dict()  # type: ignore[union-attr]
        counted = {k: v - before.get(k, 0) for k, v in now.items()}  # since the last count
        seen[:] = [now]
        return {"frames": frames[0], "tags": tags, "counters": counted}

    ops = {"open": op_open, "sub": op_sub, "adv_pub": op_adv_pub, "adv_sub": op_adv_sub, "match": op_match,
           "put": op_put, "count": op_count}
    for line in sys.stdin:
        cmd = json.loads(line)
        try:
            out = ops[cmd.pop("op")](**cmd)
        except Exception as exc:  # noqa: BLE001 - reported to the test, which fails with it
            out = {"error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(out), flush=True)
    for s in sessions.values():
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(_node() if sys.argv[1:] == ["node"] else 2)
