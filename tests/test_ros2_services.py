"""ROS 2 services over rmw_zenoh (:class:`fleet.ros2.Ros2Service`, :class:`fleet.ros2.Ros2Client`) and a
managed node's services on them (lifecycle, parameters), two Zenoh sessions on 127.0.0.1.

hiroz (an independent ROS 2 over Zenoh, in Rust) calls the same services in ``make interop``; these
tests hold the behaviour to rclcpp's and rmw_zenoh's as their sources describe it.
"""

import math
import threading
import time

import numpy as np
import pytest

from fleet import net, ros2
from fleet.ros2 import lifecycle as lc
from zenoh_procs import free_port

NAMESPACE = "/robot_7"


@pytest.fixture
def sessions():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    here, there = net.open_session(listen=(endpoint,)), net.open_session(connect=(endpoint,))
    yield here, there
    there.close()
    here.close()


@pytest.fixture
def nodes(sessions):
    here, there = sessions
    server, caller = ros2.Ros2Node(here, "server", namespace=NAMESPACE), ros2.Ros2Node(there, "caller")
    yield server, caller
    caller.close()
    server.close()


def tokens(session) -> list[dict]:
    return [ros2.parse_token(str(reply.ok.key_expr)) for reply in session.liveliness().get("@ros2_lv/**", timeout=2.0)
            if reply.ok is not None]


def request(type_name: str, **fields):
    return ros2.new_message(f"{type_name}_Request", **fields)


def test_a_call_gets_its_reply_paired_by_sequence_number_and_client_gid(nodes, sessions):
    server, caller = nodes
    seen = []

    def get_state(message):
        seen.append(message)
        return ros2.new_message("lifecycle_msgs/srv/GetState_Response",
                                current_state=ros2.new_message("lifecycle_msgs/msg/State", id=3, label="active"))

    service = server.service("~/get_state", "lifecycle_msgs/srv/GetState", get_state)
    assert service.key == ("0/robot_7/server/get_state/lifecycle_msgs::srv::dds_::GetState_/"
                           + ros2.SERVICE_TYPES["lifecycle_msgs/srv/GetState"])
    client = caller.client("/robot_7/server/get_state", "lifecycle_msgs/srv/GetState")
    time.sleep(0.3)
    for _ in range(3):
        response = client.call(request("lifecycle_msgs/srv/GetState"), timeout_s=5.0)
        assert (response.current_state.id, response.current_state.label) == (3, "active")
    assert len(seen) == 3 and service.requests == 3
    graph = {(t["kind"], t["topic"], t["type_name"]) for t in tokens(sessions[0]) if t["kind"] in ("SS", "SC")}
    assert graph == {("SS", "/robot_7/server/get_state", "lifecycle_msgs/srv/GetState"),
                     ("SC", "/robot_7/server/get_state", "lifecycle_msgs/srv/GetState")}

    # The reply's attachment as rmw_zenoh's server sends it: the call's number and the client's GID.
    import zenoh

    attachment = ros2.encode_attachment(ros2.Attachment(41, time.time_ns(), bytes(range(16))))
    (reply,) = list(sessions[1].get(service.key, payload=ros2.serialize(request("lifecycle_msgs/srv/GetState"),
                                                                        "lifecycle_msgs/srv/GetState_Request"),
                                    attachment=attachment, target=zenoh.QueryTarget.ALL_COMPLETE, timeout=5.0))
    answer = ros2.decode_attachment(reply.ok.attachment.to_bytes())
    assert (answer.sequence_number, answer.source_gid) == (41, bytes(range(16)))
    assert abs(answer.source_timestamp_ns - time.time_ns()) < 5e9


def test_bad_requests_and_failing_handlers_get_error_replies_and_the_service_goes_on(nodes, sessions):
    import zenoh

    server, caller = nodes

    def empty(message):
        if calls.pop(0):
            raise RuntimeError("the handler's bug")
        return ros2.new_message("std_srvs/srv/Empty_Response")

    calls = [True, False]
    service = server.service("reset", "std_srvs/srv/Empty", empty)
    client = caller.client("/robot_7/reset", "std_srvs/srv/Empty")
    time.sleep(0.3)
    with pytest.raises(ValueError, match="the handler's bug"):
        client.call(request("std_srvs/srv/Empty"))
    client.call(request("std_srvs/srv/Empty"))  # the next call is served
    for payload, attachment, why in ((b"\x00\x01\x00\x00", None, "carries an attachment"),
                                     (b"junk", b"\x01\x02", "attachment is 33 bytes")):
        (reply,) = list(sessions[1].get(service.key, payload=payload, attachment=attachment,
                                        target=zenoh.QueryTarget.ALL_COMPLETE, timeout=5.0))
        assert reply.ok is None and why in reply.err.payload.to_string()
    assert server.bad_samples == 2 and server.callback_errors == 1
    with pytest.raises(TimeoutError, match="no std_srvs/srv/Empty server"):
        caller.client("/robot_7/nobody", "std_srvs/srv/Empty").call(request("std_srvs/srv/Empty"), timeout_s=0.5)
    with pytest.raises(ValueError, match="unknown ROS 2 message or service type"):
        caller.client("/robot_7/reset", "std_srvs/srv/Nothing")


def change(client, transition_id: int, label: str = "") -> bool:
    transition = ros2.new_message("lifecycle_msgs/msg/Transition", id=transition_id, label=label)
    return bool(client.call(request("lifecycle_msgs/srv/ChangeState", transition=transition)).success)


def test_the_lifecycle_goes_through_rclcpps_states_and_reports_each_transition(nodes):
    server, caller = nodes
    asked, events = [], []
    fail = {lc.ACTIVATE: 1}

    def on_transition(transition, goal):
        asked.append((transition, goal))
        if fail.get(transition, 0):
            fail[transition] -= 1
            return False
        return True

    lifecycle = ros2.Lifecycle(server, on_transition=on_transition)
    caller.subscribe("/robot_7/server/transition_event", "lifecycle_msgs/msg/TransitionEvent",
                     lambda message, attachment: events.append(
                         (message.start_state.label, message.transition.id, message.goal_state.label)))
    prefix = "/robot_7/server/"
    get_state = caller.client(prefix + "get_state", "lifecycle_msgs/srv/GetState")
    change_state = caller.client(prefix + "change_state", "lifecycle_msgs/srv/ChangeState")
    available = caller.client(prefix + "get_available_transitions", "lifecycle_msgs/srv/GetAvailableTransitions")
    time.sleep(0.3)

    def state() -> str:
        return get_state.call(request("lifecycle_msgs/srv/GetState")).current_state.label

    def transitions() -> set:
        found = available.call(request("lifecycle_msgs/srv/GetAvailableTransitions")).available_transitions
        return {(d.transition.label, d.goal_state.label) for d in found}

    assert state() == "unconfigured" and not lifecycle.active
    assert transitions() == {("configure", "configuring"), ("shutdown", "shuttingdown")}
    assert not change(change_state, lc.ACTIVATE)  # not from unconfigured: nothing runs
    assert change(change_state, lc.CONFIGURE) and state() == "inactive"
    assert not change(change_state, lc.ACTIVATE) and state() == "inactive"  # its work failed: back to inactive
    assert change(change_state, 0, "activate") and state() == "active" and lifecycle.active  # by label
    assert transitions() == {("deactivate", "deactivating"), ("shutdown", "shuttingdown")}
    assert change(change_state, lc.DEACTIVATE) and change(change_state, lc.CLEANUP) and state() == "unconfigured"
    assert change(change_state, 0, "shutdown") and state() == "finalized"  # UNCONFIGURED_SHUTDOWN by its label
    assert transitions() == set() and not change(change_state, lc.CONFIGURE)
    assert [t for t, _ in asked] == [lc.CONFIGURE, lc.ACTIVATE, lc.ACTIVATE, lc.DEACTIVATE, lc.CLEANUP,
                                     lc.UNCONFIGURED_SHUTDOWN]
    assert wait_until(lambda: len(events) == 12)
    assert events[:4] == [("unconfigured", lc.CONFIGURE, "configuring"), ("configuring", 10, "inactive"),
                          ("inactive", lc.ACTIVATE, "activating"), ("activating", 31, "inactive")]
    assert events[-1] == ("shuttingdown", 50, "finalized")
    states = caller.client(prefix + "get_available_states", "lifecycle_msgs/srv/GetAvailableStates")
    graph = caller.client(prefix + "get_transition_graph", "lifecycle_msgs/srv/GetAvailableTransitions")
    assert {s.label for s in states.call(request("lifecycle_msgs/srv/GetAvailableStates")).available_states} == {
        "unconfigured", "inactive", "active", "finalized", "configuring", "cleaningup", "shuttingdown",
        "activating", "deactivating", "errorprocessing"}
    edges = graph.call(request("lifecycle_msgs/srv/GetAvailableTransitions")).available_transitions
    assert len(edges) == 7 + 10 and ("activating", "active") in {(d.start_state.label, d.goal_state.label)
                                                                  for d in edges}


def wait_until(condition, seconds: float = 5.0) -> bool:
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.05)
    return bool(condition())


def parameter_message(name: str, **value):
    return ros2.new_message("rcl_interfaces/msg/Parameter", name=name,
                            value=ros2.new_message("rcl_interfaces/msg/ParameterValue", **value))


def test_parameters_answer_as_rclcpps_and_refuse_what_their_descriptors_forbid(nodes):
    server, caller = nodes
    applied = []

    def tolerance(value):
        if value == 7.0:
            raise ValueError("seven is unlucky")
        applied.append(value)

    params = ros2.Parameters(server, [
        lc.Parameter("use_sim_time", False, read_only=True),
        lc.Parameter("transform_tolerance", 0.1, "s ahead", low=0.0, high=10.0, apply=tolerance),
        lc.Parameter("tf_broadcast", True),
        lc.Parameter("search.max_speed", 0.5, low=0.05, high=0.5),
        lc.Parameter("frame", "map", read_only=True),
    ])
    prefix = "/robot_7/server/"
    clients = {name: caller.client(prefix + name, f"rcl_interfaces/srv/{kind}") for name, kind in (
        ("list_parameters", "ListParameters"), ("get_parameters", "GetParameters"), ("set_parameters", "SetParameters"),
        ("set_parameters_atomically", "SetParametersAtomically"), ("describe_parameters", "DescribeParameters"),
        ("get_parameter_types", "GetParameterTypes"))}
    time.sleep(0.3)

    listed = clients["list_parameters"].call(request("rcl_interfaces/srv/ListParameters", prefixes=[], depth=0))
    assert listed.result.names == sorted(["use_sim_time", "transform_tolerance", "tf_broadcast", "search.max_speed",
                                          "frame"]) and listed.result.prefixes == ["search"]
    under = clients["list_parameters"].call(request("rcl_interfaces/srv/ListParameters", prefixes=["search"], depth=1))
    assert under.result.names == ["search.max_speed"]
    values = clients["get_parameters"].call(request("rcl_interfaces/srv/GetParameters",
                                                    names=["transform_tolerance", "tf_broadcast", "frame", "nothing"]))
    assert [(v.type, v.double_value, v.bool_value, v.string_value) for v in values.values] == [
        (lc.DOUBLE, 0.1, False, ""), (lc.BOOL, 0.0, True, ""), (lc.STRING, 0.0, False, "map"),
        (lc.NOT_SET, 0.0, False, "")]

    def set_one(name, **value):
        (result,) = clients["set_parameters"].call(request("rcl_interfaces/srv/SetParameters",
                                                           parameters=[parameter_message(name, **value)])).results
        return result.successful, result.reason

    assert set_one("transform_tolerance", type=lc.DOUBLE, double_value=0.25) == (True, "")
    assert set_one("transform_tolerance", type=lc.INTEGER, integer_value=2) == (True, "")  # ros2 param set's "2"
    assert applied == [0.25, 2.0] and params["transform_tolerance"] == 2.0
    for value, why in (({"type": lc.DOUBLE, "double_value": 11.0}, "within 0 .. 10"),
                       ({"type": lc.DOUBLE, "double_value": math.nan}, "finite"),
                       ({"type": lc.STRING, "string_value": "x"}, "is a float, not a str"),
                       ({"type": lc.DOUBLE, "double_value": 7.0}, "seven is unlucky"),
                       ({"type": 8}, "is not one of this node's")):
        ok, reason = set_one("transform_tolerance", **value)
        assert not ok and why in reason, (value, reason)
    assert set_one("use_sim_time", type=lc.BOOL, bool_value=True) == (False, "parameter 'use_sim_time' is read-only")
    assert set_one("nothing", type=lc.BOOL, bool_value=True) == (False, "no parameter 'nothing'")
    assert params["transform_tolerance"] == 2.0 and params["use_sim_time"] is False

    atomically = clients["set_parameters_atomically"]
    result = atomically.call(request("rcl_interfaces/srv/SetParametersAtomically", parameters=[
        parameter_message("tf_broadcast", type=lc.BOOL, bool_value=False),
        parameter_message("search.max_speed", type=lc.DOUBLE, double_value=9.0)])).result
    assert not result.successful and "within" in result.reason and params["tf_broadcast"] is True  # none set
    result = atomically.call(request("rcl_interfaces/srv/SetParametersAtomically", parameters=[
        parameter_message("tf_broadcast", type=lc.BOOL, bool_value=False),
        parameter_message("search.max_speed", type=lc.DOUBLE, double_value=0.3)])).result
    assert result.successful and params["tf_broadcast"] is False and params["search.max_speed"] == 0.3

    described = clients["describe_parameters"].call(request("rcl_interfaces/srv/DescribeParameters",
                                                            names=["transform_tolerance", "frame"])).descriptors
    assert (described[0].type, described[0].description, described[0].read_only) == (lc.DOUBLE, "s ahead", False)
    (span,) = described[0].floating_point_range
    assert (span.from_value, span.to_value) == (0.0, 10.0) and described[1].read_only
    types = clients["get_parameter_types"].call(request("rcl_interfaces/srv/GetParameterTypes",
                                                        names=["tf_broadcast", "frame", "nothing"])).types
    assert list(types) == [lc.BOOL, lc.STRING, lc.NOT_SET]


def test_calls_from_several_threads_each_get_their_own_reply(nodes):
    server, caller = nodes
    server.service("echo_state", "lifecycle_msgs/srv/ChangeState",
                   lambda message: ros2.new_message("lifecycle_msgs/srv/ChangeState_Response",
                                                    success=message.transition.id % 2 == 1))
    client = caller.client("/robot_7/echo_state", "lifecycle_msgs/srv/ChangeState")
    time.sleep(0.3)
    answers = {}

    def call(i):
        answers[i] = change(client, i)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=20)
    assert answers == {i: i % 2 == 1 for i in range(8)}
    assert np.all(np.diff(sorted(answers)) == 1)
