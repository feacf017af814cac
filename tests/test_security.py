"""A secure fleet on 127.0.0.1: Zenoh over mutual TLS with certificates made here, and the
router's access control (`vgm secure-config`). Every allowed path works; every denial shows."""

import copy
import json
import threading
import time
from pathlib import Path

import pytest

from fleet import net, security, wire
from fleet.client import LocalizationClient
from test_service import _request
from zenoh_procs import REPO, VGM, free_port, spawn, stop, wait_for_workers

FLEET = "sec"
READY_MADE = REPO / "configs" / "zenoh" / "secure"
# What configs/zenoh/secure/ was written with (its README.md has the command).
READY_MADE_FLEET = dict(robots=["robot-0", "robot-1", "robot-2"], schedulers=["s0"], workers=["w0", "w1"],
                        simulators=["sim"], monitors=["ops"])


def _load(path) -> dict:
    """A file `vgm secure-config` wrote: comment lines, then JSON (a subset of JSON5)."""
    return json.loads("".join(line for line in Path(path).read_text().splitlines(keepends=True)
                              if not line.lstrip().startswith("//")))


def _open(config: dict, *, timeout_ms: int | None = None):
    import zenoh

    config = copy.deepcopy(config)
    if timeout_ms is not None:  # fail instead of waiting for the router forever
        config["connect"].update(timeout_ms=timeout_ms, exit_on_failure=True)
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def _get(session, key, timeout=1.0) -> list[str]:
    """The keys of the ok replies to a get on ``key`` (an error reply counts too, as ``error: ...``)."""
    return [str(r.ok.key_expr) if r.ok is not None else f"error: {r.err.payload.to_string()}"
            for r in session.get(key, timeout=timeout)]


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """`vgm secure-config --dev-certs` for a small fleet; plus robot r9, signed by the fleet's CA
    but not in the router's list, and robot r0 of another CA."""
    import subprocess

    out = tmp_path_factory.mktemp("secure")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    args = ["secure-config", "--out", str(out), "--fleet", FLEET, "--robots", "r0,r1", "--schedulers", "s0,probe",
            "--workers", "w0,w1", "--monitors", "ops", "--listen", endpoint, "--connect", endpoint, "--dev-certs"]
    result = subprocess.run(VGM + args, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    ca = (out / "certs" / "ca.pem").read_bytes()
    security.write_dev_certs(out / "certs", [security.Identity("robot", "r9")])
    assert (out / "certs" / "ca.pem").read_bytes() == ca  # run again: the same CA, one certificate more
    other = security.write_secure_configs(out / "other", fleet=FLEET, robots=["r0"], listen=(endpoint,),
                                          connect=(endpoint,), dev_certs=True)
    files = {p.stem: p for p in (out / "clients").glob("*.json5")}
    return {"out": out, "endpoint": endpoint, "router": out / "router.json5", "files": files,
            "config": {name: _load(path) for name, path in files.items()}, "other": _load(other["robot-r0"])}


@pytest.fixture(scope="module")
def fleet(pki, small_floor):
    """Router, scheduler s0 and worker w0, each its own process, every one a TLS client of the router."""
    endpoint, files = pki["endpoint"], pki["files"]
    procs = [spawn(["router", "--zenoh", str(pki["router"])])]
    try:
        procs.append(spawn(["scheduler", "--id", "s0", "--fleet", FLEET, "--zenoh", str(files["scheduler-s0"]),
                            "--connect", endpoint, "--attempt-timeout-ms", "1500"]))
        procs.append(spawn(["worker", "--id", "w0", "--map", str(small_floor.path), "--fleet", FLEET,
                            "--zenoh", str(files["worker-w0"]), "--connect", endpoint]))
        wait_for_workers(endpoint, FLEET, 1, zenoh_config=files["monitor-ops"])
        sessions = {}
        for name in ("robot-r0", "robot-r1", "scheduler-probe", "worker-w1", "monitor-ops"):
            sessions[name] = _open(pki["config"][name], timeout_ms=10000)
        yield {**pki, "procs": procs, "sessions": sessions}
        for session in sessions.values():
            session.close()
    finally:
        stop(procs[::-1])


def test_every_written_config_is_valid_zenoh(pki):
    """zenoh.Config rejects unknown keys and values (shown with a typo): every file loads."""
    import zenoh

    for path in [pki["router"], *pki["files"].values()]:
        zenoh.Config.from_file(str(path))
    router = _load(pki["router"])
    tls = router["transport"]["link"]["tls"]
    assert router["mode"] == "router" and router["transport"]["link"]["protocols"] == ["tls"]
    assert tls["enable_mtls"] is True and Path(tls["listen_certificate"]).is_file()
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]}["robot-r0"] == ["robot-r0"]
    typo = copy.deepcopy(router)
    typo["transport"]["link"]["tls"]["enable_mlts"] = typo["transport"]["link"]["tls"].pop("enable_mtls")
    with pytest.raises(Exception, match="unknown field `enable_mlts`"):
        zenoh.Config.from_json5(json.dumps(typo))
    bad = copy.deepcopy(router)
    bad["access_control"]["rules"][0]["messages"] = ["publish"]
    with pytest.raises(Exception, match="unknown variant `publish`"):
        zenoh.Config.from_json5(json.dumps(bad))


def test_ready_made_configs_are_what_the_generator_writes():
    """configs/zenoh/secure/ is `vgm secure-config` output (see its README.md) and loads in Zenoh."""
    import zenoh

    who = security.identities(**READY_MADE_FLEET)
    certs = Path("configs/zenoh/secure/certs")  # relative: the fleet's processes run in the repository
    assert _load(READY_MADE / "router.json5") == security.router_config("default", who, certs)
    for identity in who:
        path = READY_MADE / "clients" / f"{identity.name}.json5"
        assert _load(path) == security.client_config(identity, certs)
        zenoh.Config.from_file(str(path))
    zenoh.Config.from_file(str(READY_MADE / "router.json5"))
    assert sorted(p.stem for p in (READY_MADE / "clients").glob("*.json5")) == sorted(i.name for i in who)


def test_a_robot_is_localized_through_router_scheduler_and_worker_over_tls(fleet, small_floor):
    endpoint, files = fleet["endpoint"], fleet["files"]
    for robot in ("r0", "r1"):
        with LocalizationClient(robot, fleet=FLEET, connect=(endpoint,), zenoh_config=str(files[f"robot-{robot}"])
                                ) as client:
            deadline = time.monotonic() + 10
            while client.directory.schedulers != ["s0"] and time.monotonic() < deadline:
                time.sleep(0.05)
            assert client.directory.schedulers == ["s0"]  # the scheduler's liveliness reaches the robot
            assert client.key == net.scheduler_localize_key(FLEET, "s0", robot)
            reply = client.localize(_request(small_floor, 1, robot=robot), timeout_s=5.0)
            assert reply.status == "ok" and reply.worker_id == "w0", reply
            # The shared key works too.
            session = client.session
            answers = list(session.get(net.localize_key(FLEET, robot), timeout=5.0,
                                       payload=wire.encode_request(_request(small_floor, 2, robot=robot))))
            assert wire.decode_reply(answers[0].ok.payload.to_bytes()).status == "ok"


def test_a_robot_cannot_ask_for_another_robot_nor_the_workers(fleet, small_floor):
    r0 = fleet["sessions"]["robot-r0"]
    payload = wire.encode_request(_request(small_floor, 3, robot="r1"))
    for key in (net.localize_key(FLEET, "r1"), net.scheduler_localize_key(FLEET, "s0", "r1"),
                net.localize_key(FLEET, "*"), net.scheduler_localize_key(FLEET, "*", "*"),
                net.worker_key(FLEET, "w0", "match"), net.worker_key(FLEET, "w0", "info")):
        assert list(r0.get(key, payload=payload, timeout=1.0)) == [], key
    # As a client: r0's credentials asking as r1 get no answer at all.
    with LocalizationClient("r1", fleet=FLEET, session=r0) as client:
        reply = client.localize(_request(small_floor, 4, robot="r1"), timeout_s=1.5)
    assert reply.status == "no_reply"
    # The scheduler (and probe, a scheduler identity) may ask the worker.
    assert _get(fleet["sessions"]["scheduler-probe"], net.worker_key(FLEET, "w0", "info")) == [
        net.worker_key(FLEET, "w0", "info")]


def test_a_robot_publishes_only_its_own_pose(fleet):
    sessions = fleet["sessions"]
    seen = {"ops": [], "r1": []}
    lock = threading.Lock()

    def keep(who):
        def on_sample(sample):
            with lock:
                seen[who].append((str(sample.key_expr), sample.payload.to_bytes()))
        return on_sample

    subs = [sessions["monitor-ops"].declare_subscriber(net.robot_key(FLEET, "*", "pose"), keep("ops")),
            sessions["robot-r1"].declare_subscriber(f"vgm/{FLEET}/robot/r1/*", keep("r1"))]
    try:
        time.sleep(0.5)
        r0, r1 = sessions["robot-r0"], sessions["robot-r1"]
        own = r0.declare_publisher(net.robot_key(FLEET, "r0", "pose"))
        forged = r0.declare_publisher(net.robot_key(FLEET, "r1", "pose"))
        time.sleep(0.5)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not seen["ops"]:
            own.put(b"r0 by r0")
            forged.put(b"r1 by r0")
            r0.put(net.robot_key(FLEET, "r1", "cmd_vel"), b"stop, r1")
            time.sleep(0.2)
        r1.put(net.robot_key(FLEET, "r1", "pose"), b"r1 by r1")
        time.sleep(0.5)
        own.undeclare()
        forged.undeclare()
    finally:
        for sub in subs:
            sub.undeclare()
    ops = {(key, payload) for key, payload in seen["ops"]}
    assert (net.robot_key(FLEET, "r0", "pose"), b"r0 by r0") in ops
    assert (net.robot_key(FLEET, "r1", "pose"), b"r1 by r1") in ops
    assert all(payload != b"r1 by r0" for _, payload in seen["ops"] + seen["r1"])
    assert all(b"by r0" not in payload and b"stop" not in payload for _, payload in seen["r1"])


def test_only_a_worker_answers_on_its_own_worker_keys(fleet):
    """A robot, and another worker, declaring queryables on w0's keys (or a new worker's) never get a
    query; their liveliness tokens as workers never reach the scheduler."""
    sessions = fleet["sessions"]
    probe = sessions["scheduler-probe"]
    called = []

    def rogue(who):
        def on_query(query):
            called.append((who, str(query.key_expr)))
            with query:
                query.reply(query.key_expr, b"{}")
        return on_query

    declared = [sessions["robot-r1"].declare_queryable(net.worker_key(FLEET, "w0", "match"), rogue("r1")),
                sessions["robot-r1"].declare_queryable(net.worker_key(FLEET, "fake", "info"), rogue("r1")),
                sessions["worker-w1"].declare_queryable(net.worker_key(FLEET, "w0", "info"), rogue("w1")),
                sessions["worker-w1"].declare_queryable(net.worker_key(FLEET, "w1", "info"), rogue("w1 own"))]
    tokens = [sessions["robot-r1"].liveliness().declare_token(net.alive_key(FLEET, "fake"))]
    try:
        time.sleep(1.0)
        assert _get(probe, net.worker_key(FLEET, "fake", "info")) == []
        assert _get(probe, net.worker_key(FLEET, "w0", "info")) == [net.worker_key(FLEET, "w0", "info")]
        assert _get(probe, net.worker_key(FLEET, "w1", "info")) == [net.worker_key(FLEET, "w1", "info")]
        alive = [str(r.ok.key_expr) for r in probe.liveliness().get(net.alive_key(FLEET), timeout=1.0) if r.ok]
        assert alive == [net.alive_key(FLEET, "w0")]
        status = _status(fleet)
        assert set(status["workers"]) == {"w0"}
    finally:
        for d in declared + tokens:
            d.undeclare()
    assert called == [("w1 own", net.worker_key(FLEET, "w1", "info"))]


def _status(fleet) -> dict:
    import subprocess

    result = subprocess.run(VGM + ["status", "--fleet", FLEET, "--json", "--zenoh", str(fleet["files"]["monitor-ops"]),
                                   "--connect", fleet["endpoint"]], cwd=REPO, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(result.stdout)


def test_sessions_without_the_right_credentials_are_refused(fleet):
    import zenoh

    good = fleet["config"]["robot-r0"]
    tls = good["transport"]["link"]["tls"]
    no_cert = copy.deepcopy(good)
    for key in ("connect_private_key", "connect_certificate"):
        del no_cert["transport"]["link"]["tls"][key]
    no_cert["transport"]["link"]["tls"]["enable_mtls"] = False
    foreign = copy.deepcopy(good)  # a certificate of another CA, for the same name
    for key in ("connect_private_key", "connect_certificate"):
        foreign["transport"]["link"]["tls"][key] = fleet["other"]["transport"]["link"]["tls"][key]
    wrong_root = copy.deepcopy(good)  # a client that does not trust the router
    wrong_root["transport"]["link"]["tls"]["root_ca_certificate"] = fleet["other"]["transport"]["link"]["tls"][
        "root_ca_certificate"]
    plain = {"mode": "client", "connect": {"endpoints": [fleet["endpoint"].replace("tls/", "tcp/")]},
             "scouting": {"multicast": {"enabled": False}}}
    refused = {}

    def attempt(label, config):
        try:
            _open(config, timeout_ms=2500).close()
            refused[label] = False
        except zenoh.ZError:
            refused[label] = True

    threads = [threading.Thread(target=attempt, args=item) for item in
               (("no certificate", no_cert), ("another CA's certificate", foreign), ("untrusted router", wrong_root),
                ("plain tcp", plain))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    assert refused == dict.fromkeys(("no certificate", "another CA's certificate", "untrusted router", "plain tcp"),
                                    True)
    assert Path(tls["connect_certificate"]).is_file()
    # Signed by the fleet's CA but in no policy: it connects, and everything it sends is dropped.
    r9 = copy.deepcopy(good)
    for key, suffix in (("connect_private_key", "-key.pem"), ("connect_certificate", ".pem")):
        r9["transport"]["link"]["tls"][key] = str(fleet["out"] / "certs" / f"robot-r9{suffix}")
    session = _open(r9, timeout_ms=5000)
    try:
        assert _get(session, net.localize_key(FLEET, "r9")) == []
        assert _get(session, net.localize_key(FLEET, "r0")) == []
    finally:
        session.close()


def test_password_identities_over_tls(tmp_path):
    """auth=password: the user name is the identity; a wrong password, or another's name, is refused."""
    import zenoh

    endpoint = f"tls/127.0.0.1:{free_port()}"
    files = security.write_secure_configs(tmp_path, fleet=FLEET, robots=["r0", "r1"], schedulers=["s0"],
                                          listen=(endpoint,), connect=(endpoint,), auth="password", dev_certs=True)
    assert (tmp_path / "passwords.txt").stat().st_mode & 0o077 == 0
    assert not list((tmp_path / "certs").glob("robot-*"))  # no client certificates in this mode
    router = zenoh.open(zenoh.Config.from_file(str(files["router"])))
    sessions = []
    try:
        config = {name: _load(files[name]) for name in ("robot-r0", "robot-r1", "scheduler-s0")}
        sessions += [_open(config[n], timeout_ms=5000) for n in ("scheduler-s0", "robot-r0")]
        s0, r0 = sessions

        def answer(query):
            with query:
                query.reply(query.key_expr, b"ok")

        queryable = s0.declare_queryable(net.localize_key(FLEET), answer)
        time.sleep(0.5)
        assert _get(r0, net.localize_key(FLEET, "r0")) == [net.localize_key(FLEET, "r0")]
        assert _get(r0, net.localize_key(FLEET, "r1")) == []
        queryable.undeclare()
        wrong = copy.deepcopy(config["robot-r0"])
        wrong["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
        as_r1 = copy.deepcopy(config["robot-r0"])
        as_r1["transport"]["auth"]["usrpwd"]["user"] = "robot-r1"
        nobody = copy.deepcopy(config["robot-r0"])
        del nobody["transport"]["auth"]
        for label, bad in (("wrong password", wrong), ("another's name", as_r1), ("no password", nobody)):
            with pytest.raises(zenoh.ZError):
                _open(bad, timeout_ms=1500).close()
    finally:
        for session in sessions[::-1]:
            session.close()
        router.close()


def test_bad_identities_are_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="robot id"):
        security.write_secure_configs(tmp_path, robots=["r 0"], dev_certs=True)
    with pytest.raises(ValueError, match="twice"):
        security.write_secure_configs(tmp_path, robots=["r0", "r0"], dev_certs=True)
    with pytest.raises(FileNotFoundError, match="ca.pem"):
        security.write_secure_configs(tmp_path, robots=["r0"])
    assert not (tmp_path / "router.json5").exists()
