"""A secure fleet on 127.0.0.1: Zenoh over mutual TLS with certificates made here, and the
router's access control (`vgm secure-config`). Every allowed path works; every denial shows."""

import copy
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fleet import net, security, wire
from fleet.client import LocalizationClient
from test_service import _request
from zenoh_procs import REPO, VGM, free_port, spawn, stop, wait_for_workers

FLEET = "sec"
READY_MADE = REPO / "configs" / "zenoh" / "secure"
# What configs/zenoh/secure/ was written with (its README.md has the command).
READY_MADE_FLEET = dict(robots=["robot-0", "robot-1", "robot-2"], schedulers=["s0"], workers=["w0", "w1"],
                        simulators=["sim"], monitors=["ops"], operators=["rviz"])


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


# --- ROS 2 (rmw_zenoh) through the same router -------------------------------------------------------

DOMAIN = 3  # not the default 0: the rules are written for the configured ROS_DOMAIN_ID
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOM = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
LISTEN_S = 5.0  # how long a test waits for what must arrive (a sample, a token); a busy machine is slower
QUIET_S = 0.7  # how long it waits, once the allowed path delivered, before asserting that the refused did not


def _wait(condition, seconds: float = LISTEN_S, *, every=None) -> bool:
    """Polls ``condition`` (calling ``every`` first each time: publish again) until true or ``seconds``."""
    end = time.monotonic() + seconds
    while True:
        if every is not None:
            every()
        if condition():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.1)


def _x(message) -> float:
    """The x a test put in a message: the sender's tag."""
    if hasattr(message, "transforms"):
        return message.transforms[0].transform.translation.x
    return message.pose.pose.position.x


def _message(type_name, tag: float):
    from fleet import ros2

    now = time.time_ns()
    if type_name == ODOM:
        return ros2.odometry(now, x=tag, y=0.0, yaw=0.0, vx=0.0, vy=0.0, omega=0.0)
    if type_name == TF:
        return ros2.transform(now, x=tag, y=0.0, yaw=0.0)
    return ros2.pose_with_covariance(now, x=tag, y=0.0, yaw=0.0, covariance_xy_yaw=0.01 * np.eye(3))


class _Heard:
    """The tags each (listener, topic) heard, from Zenoh's threads."""

    def __init__(self):
        self.lock = threading.Lock()
        self.tags: dict[tuple[str, str], list[float]] = {}

    def subscribe(self, node, who: str, topic: str, type_name: str = POSE) -> None:
        def on_message(message, attachment):
            with self.lock:
                self.tags.setdefault((who, topic), []).append(_x(message))
        node.subscribe(topic, type_name, on_message)

    def __call__(self, who: str, topic: str) -> set[float]:
        with self.lock:
            return set(self.tags.get((who, topic), ()))


def _answer_parameters(query) -> None:
    """A ROS 2 service server as rmw_zenoh makes one: a queryable that replies on the query's key."""
    with query:
        query.reply(query.key_expr, b"parameters")


def _tokens(session) -> list[str]:
    """The rmw_zenoh liveliness tokens of the domain that the router lets ``session`` see."""
    replies = session.liveliness().get(f"@ros2_lv/{DOMAIN}/**", timeout=1.0)
    return sorted(str(reply.ok.key_expr) for reply in replies if reply.ok is not None)


@pytest.fixture(scope="module")
def ros2_fleet(tmp_path_factory):
    """`vgm secure-config` for two ROS 2 robots (r0 in its default namespace /r0, r1 in /site_a/r1) and
    an operator (RViz) on ROS domain 3; the router in this process, every session a TLS client of it,
    robot r0 with two sessions (two processes of one robot: its base driver and its Nav2)."""
    import subprocess

    import zenoh

    out = tmp_path_factory.mktemp("secure-ros2")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    args = ["secure-config", "--out", str(out), "--fleet", FLEET, "--robots", "r0,r1", "--operators", "rviz",
            "--ros2-domain", str(DOMAIN), "--ros2-namespace", "r1=/site_a/r1", "--listen", endpoint,
            "--connect", endpoint, "--dev-certs"]
    result = subprocess.run(VGM + args, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    router = zenoh.open(zenoh.Config.from_file(str(out / "router.json5")))
    sessions = {}
    try:
        for name in ("robot-r0", "robot-r0", "robot-r1", "operator-rviz"):
            label = name if name not in sessions else f"{name} b"
            sessions[label] = _open(_load(out / "clients" / f"{name}.json5"), timeout_ms=10000)
        yield {"out": out, "sessions": sessions}
    finally:
        for session in sessions.values():
            session.close()
        router.close()


@pytest.fixture
def nodes(ros2_fleet):
    """Makes ROS 2 nodes (fleet.ros2, rmw_zenoh's protocol) on the fleet's sessions; closes them after the test."""
    from fleet import ros2

    made = []

    def node(session_name, name, namespace):
        made.append(ros2.Ros2Node(ros2_fleet["sessions"][session_name], name, namespace=namespace, domain=DOMAIN))
        return made[-1]

    yield node
    for n in made:
        n.close()


def test_a_ros2_robot_works_in_its_own_namespace(ros2_fleet, nodes):
    """Two processes of robot r0 (two sessions, one certificate) talk on /r0's topics, services and
    transient-local topics, and see each other's nodes; the operator sees them too."""
    import zenoh.ext

    sessions = ros2_fleet["sessions"]
    heard = _Heard()
    base, nav = nodes("robot-r0", "base", "/r0"), nodes("robot-r0 b", "nav", "/r0")
    rviz = nodes("operator-rviz", "rviz", "/")
    heard.subscribe(nav, "nav", "odom", ODOM)
    heard.subscribe(base, "base", "amcl_pose")
    heard.subscribe(base, "base", "tf", TF)
    heard.subscribe(rviz, "rviz", "/r0/amcl_pose")
    odom, pose, tf = publishers = (base.publisher("odom", ODOM), nav.publisher("amcl_pose", POSE),
                                   nav.publisher("tf", TF))

    def publish():
        for publisher in publishers:
            publisher.publish(_message(publisher.type_name, 1.0))

    assert _wait(lambda: heard("nav", "odom") and heard("base", "amcl_pose") and heard("base", "tf")
                 and heard("rviz", "/r0/amcl_pose"), every=publish), heard.tags
    # Graph: each process sees the other's node and endpoints, and so does the operator.
    theirs = {base.token_key, odom.token_key, nav.token_key, pose.token_key, tf.token_key}
    assert _wait(lambda: all(theirs <= set(_tokens(sessions[name]))
                             for name in ("robot-r0", "robot-r0 b", "operator-rviz")))
    # A service of its own (rmw_zenoh: a queryable on the service's key) answers the robot's other process.
    service = f"{DOMAIN}/r0/base/get_parameters/rcl_interfaces::srv::dds_::GetParameters_/RIHS01_{'0' * 64}"

    queryable = sessions["robot-r0"].declare_queryable(service, _answer_parameters)
    # A transient-local topic (its map, rmw_zenoh's advanced publisher with a cache): a late subscriber
    # of the robot, and the operator's, get what was published before they came.
    map_key = f"{DOMAIN}/r0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_{'1' * 64}"
    latched = zenoh.ext.declare_advanced_publisher(
        sessions["robot-r0"], map_key, cache=zenoh.ext.CacheConfig(1), publisher_detection=True,
        sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=0.5))
    latched.put(b"the map")
    late = {"nav": [], "rviz": []}
    subscribers = [zenoh.ext.declare_advanced_subscriber(
        sessions[name], map_key, lambda sample, who=who: late[who].append(sample.payload.to_bytes()),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
        for name, who in (("robot-r0 b", "nav"), ("operator-rviz", "rviz"))]
    try:
        assert _wait(lambda: _get(sessions["robot-r0 b"], service) == [service])
        assert _wait(lambda: late == {"nav": [b"the map"], "rviz": [b"the map"]}), late
    finally:
        for entity in [queryable, latched, *subscribers]:
            entity.undeclare()


def test_a_robot_is_refused_on_another_robots_namespace(ros2_fleet, nodes):
    """r0's certificate publishing into r1's namespace, listening there, declaring r1's nodes or
    endpoints on r1's topics, or asking r1's services: nothing reaches anyone; r1's own traffic does."""
    from fleet import ros2

    sessions = ros2_fleet["sessions"]
    heard = _Heard()
    r1, rviz = nodes("robot-r1", "base", "/site_a/r1"), nodes("operator-rviz", "rviz", "/")
    forger = nodes("robot-r0", "base", "/site_a/r1")  # r0 posing as a node of r1
    own = nodes("robot-r0", "spy", "/r0")  # r0's own node, with endpoints on r1's topics
    # r0's listeners in its other session: within one session Zenoh delivers without the router.
    listener = nodes("robot-r0 b", "spy", "/r0")
    heard.subscribe(r1, "r1", "odom", ODOM)
    heard.subscribe(rviz, "rviz", "/site_a/r1/odom", ODOM)
    heard.subscribe(listener, "r0", "/site_a/r1/odom", ODOM)
    wildcard = []
    over_all = sessions["robot-r0 b"].declare_subscriber(f"{DOMAIN}/**", lambda s: wildcard.append(str(s.key_expr)))
    real, forged = r1.publisher("odom", ODOM), forger.publisher("odom", ODOM)
    aimed = own.publisher("/site_a/r1/odom", ODOM)

    def publish():
        real.publish(_message(ODOM, 1.0))
        forged.publish(_message(ODOM, 66.0))
        aimed.publish(_message(ODOM, 67.0))

    assert _wait(lambda: heard("r1", "odom") and heard("rviz", "/site_a/r1/odom"), every=publish), heard.tags
    time.sleep(QUIET_S)
    publish()
    time.sleep(QUIET_S)
    assert heard("r1", "odom") == {1.0} and heard("rviz", "/site_a/r1/odom") == {1.0}
    over_all.undeclare()
    assert heard("r0", "/site_a/r1/odom") == set() and wildcard == []
    # The graph: r0's forged node and its endpoint on r1's topic are seen by no one; r0's own node is.
    assert _wait(lambda: {r1.token_key, real.token_key, own.token_key} <= set(_tokens(sessions["operator-rviz"])))
    for viewer in ("operator-rviz", "robot-r1", "robot-r0 b"):
        seen = _tokens(sessions[viewer])
        assert forger.token_key not in seen and forged.token_key not in seen and aimed.token_key not in seen, viewer
    assert own.token_key in _tokens(sessions["robot-r0 b"])
    assert ros2.parse_token(forger.token_key)["namespace"] == "/site_a/r1"  # the forgery was well-formed
    # r0 sees only its own namespace's graph, not r1's.
    assert r1.token_key not in _tokens(sessions["robot-r0 b"]) and real.token_key not in _tokens(sessions["robot-r0 b"])
    # r1's service is not r0's to ask.
    service = f"{DOMAIN}/site_a/r1/base/get_parameters/rcl_interfaces::srv::dds_::GetParameters_/RIHS01_{'0' * 64}"

    queryable = sessions["robot-r1"].declare_queryable(service, _answer_parameters)
    try:
        time.sleep(0.5)
        assert _get(sessions["robot-r0"], service) == []
    finally:
        queryable.undeclare()


def test_only_the_operator_writes_the_global_initialpose(ros2_fleet, nodes):
    """A robot's /initialpose (global: every robot's filter restarts there) or another robot's
    <ns>/initialpose reaches no one; the operator's (RViz's 2D Pose Estimate) reaches each robot that
    listens; a robot's global /tf reaches no one."""
    heard = _Heard()
    r0, r1, rviz = nodes("robot-r0", "agent", "/r0"), nodes("robot-r1", "agent", "/site_a/r1"), nodes(
        "operator-rviz", "rviz", "/")
    for who, node in (("r0", r0), ("r1", r1)):
        heard.subscribe(node, who, "/initialpose")
        heard.subscribe(node, who, "initialpose")
    heard.subscribe(rviz, "rviz", "/tf", TF)
    # The robots' publishers in sessions of their own (within one session Zenoh delivers without the router).
    rogue = nodes("robot-r0 b", "rogue", "/r0")
    from_r0 = rogue.publisher("/initialpose", POSE)
    into_r0 = r1.publisher("/r0/initialpose", POSE)
    global_tf = rogue.publisher("/tf", TF)
    operator_global, operator_r0 = rviz.publisher("/initialpose", POSE), rviz.publisher("/r0/initialpose", POSE)

    def publish():
        from_r0.publish(_message(POSE, 66.0))
        into_r0.publish(_message(POSE, 67.0))
        global_tf.publish(_message(TF, 68.0))
        operator_global.publish(_message(POSE, 1.0))
        operator_r0.publish(_message(POSE, 2.0))

    assert _wait(lambda: heard("r0", "/initialpose") and heard("r1", "/initialpose") and heard("r0", "initialpose"),
                 every=publish), heard.tags
    time.sleep(QUIET_S)
    publish()
    time.sleep(QUIET_S)
    assert heard("r0", "/initialpose") == {1.0} and heard("r1", "/initialpose") == {1.0}
    assert heard("r0", "initialpose") == {2.0} and heard("r1", "initialpose") == set()
    assert heard("rviz", "/tf") == set()


def test_without_an_operator_no_one_may_write_the_global_initialpose(tmp_path):
    """The rules themselves: each robot may listen on /initialpose, no identity may publish it."""
    import zenoh

    who = security.identities(robots=["r0", "r1"], schedulers=["s0"], workers=["w0"], simulators=["sim"],
                              monitors=["ops"])
    acl = security.access_control(FLEET, who)
    hint = zenoh.KeyExpr(f"0/initialpose/{'geometry_msgs::msg::dds_::PoseWithCovarianceStamped_'}/RIHS01_{'2' * 64}")
    by_id = {rule["id"]: rule for rule in acl["rules"]}

    def allowed(name, flow, message, key):
        policy = next(p for p in acl["policies"] if p["id"] == name)
        return any(flow in by_id[r]["flows"] and message in by_id[r]["messages"]
                   and any(zenoh.KeyExpr(k).includes(key) for k in by_id[r]["key_exprs"]) for r in policy["rules"])

    assert not any(allowed(i.name, "ingress", "put", hint) for i in who)
    assert all(allowed(f"robot-{r}", "egress", "put", hint) for r in ("r0", "r1"))
    assert allowed("robot-r0", "ingress", "put", zenoh.KeyExpr(f"0/r0/initialpose/x/RIHS01_{'2' * 64}"))


def test_ros2_namespaces_that_would_share_keys_are_refused(tmp_path):
    """Two robots in one namespace (``robot-0`` and ``robot_0`` both default to /robot_0), one inside
    another's, the root, or one that holds the operator's /initialpose would give one robot another's keys."""
    for robots, namespaces, match in (
            (["robot-0", "robot_0"], {}, "robot-0 and robot_0 .*'/robot_0'"),
            (["a", "b"], {"b": "/a/b"}, "inside"),
            (["a"], {"a": "/"}, "root"),
            (["initialpose"], {}, "/initialpose"),
            (["a"], {"a": "/bad name"}, "namespace"),
            (["a"], {"z": "/z"}, "not a robot")):
        with pytest.raises(ValueError, match=match):
            security.write_secure_configs(tmp_path, robots=robots, ros2_namespaces=namespaces, dev_certs=True)
    assert not (tmp_path / "router.json5").exists()


def test_the_access_rules_hold_across_a_mesh_of_two_routers(tmp_path, small_floor):
    """``vgm secure-config --mesh``: routers A and B, each the other's TLS client with the routers'
    certificate, both with the fleet's access control. The robot on A, the scheduler and the worker
    on B: the robot is localized through both routers, and still reaches only its own keys (asking
    as another robot gets nothing, a pose forged for another robot reaches no one on B)."""
    a, b = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    written = security.write_secure_configs(tmp_path, fleet=FLEET, robots=["r0", "r1"], schedulers=["s0"],
                                            workers=["w0"], monitors=["ops"], listen=(a,), mesh=(b,),
                                            connect=(a, b), dev_certs=True)
    assert _load(written["router"])["connect"]["endpoints"] == [b]
    assert _load(written["router-1"])["connect"]["endpoints"] == [a]
    assert _load(written["router-1"])["listen"]["endpoints"] == [b]
    procs = [spawn(["router", "--zenoh", str(written[name])]) for name in ("router", "router-1")]
    sessions = {}
    try:
        procs.append(spawn(["scheduler", "--id", "s0", "--fleet", FLEET, "--zenoh", str(written["scheduler-s0"]),
                            "--connect", b]))
        procs.append(spawn(["worker", "--id", "w0", "--map", str(small_floor.path), "--fleet", FLEET,
                            "--zenoh", str(written["worker-w0"]), "--connect", b]))
        wait_for_workers(b, FLEET, 1, zenoh_config=written["monitor-ops"])
        ops_config, r0_config = _load(written["monitor-ops"]), _load(written["robot-r0"])
        ops_config["connect"]["endpoints"], r0_config["connect"]["endpoints"] = [b], [a]  # on B; the robot on A
        sessions = {"ops": _open(ops_config, timeout_ms=10000), "r0": _open(r0_config, timeout_ms=10000)}
        with LocalizationClient("r0", fleet=FLEET, session=sessions["r0"]) as client:
            deadline = time.monotonic() + 10
            while client.directory.schedulers != ["s0"] and time.monotonic() < deadline:
                time.sleep(0.05)
            assert client.directory.schedulers == ["s0"]  # B's scheduler's token, seen through A
            reply = client.localize(_request(small_floor, 1, robot="r0"), timeout_s=5.0)
            assert reply.status == "ok" and reply.worker_id == "w0", reply
        with LocalizationClient("r1", fleet=FLEET, session=sessions["r0"]) as client:
            assert client.localize(_request(small_floor, 2, robot="r1"), timeout_s=1.5).status == "no_reply"
        seen = []
        sub = sessions["ops"].declare_subscriber(net.robot_key(FLEET, "*", "pose"),
                                                 lambda sample: seen.append(sample.payload.to_bytes()))
        time.sleep(0.5)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and b"r0 by r0" not in seen:
            sessions["r0"].put(net.robot_key(FLEET, "r0", "pose"), b"r0 by r0")
            sessions["r0"].put(net.robot_key(FLEET, "r1", "pose"), b"r1 by r0")
            time.sleep(0.2)
        time.sleep(0.3)
        sub.undeclare()
        assert b"r0 by r0" in seen and b"r1 by r0" not in seen, seen
    finally:
        for session in sessions.values():
            session.close()
        stop(procs[::-1])
