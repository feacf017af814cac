"""A managed node's services without rclcpp: the lifecycle and the parameters, as every ROS 2 node has them.

:class:`Lifecycle` is ``rclcpp_lifecycle``'s state machine (REP-2011's design "managed nodes",
``lifecycle_msgs``): the primary states unconfigured, inactive, active and finalized, the
transitions between them through their transition states, and its five services under the
node (``~/get_state``, ``~/change_state``, ``~/get_available_states``,
``~/get_available_transitions``, ``~/get_transition_graph``) plus ``~/transition_event``: what
Nav2's lifecycle manager and ``ros2 lifecycle`` drive. :class:`Parameters` is rclcpp's parameter
services (``~/list_parameters``, ``~/get_parameters``, ``~/set_parameters``,
``~/set_parameters_atomically``, ``~/describe_parameters``, ``~/get_parameter_types``): what
``ros2 param`` calls. Both run on Zenoh's threads and take a :class:`fleet.ros2.Ros2Node`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from fleet._ros2_messages import new_message

log = logging.getLogger(__name__)

# lifecycle_msgs/msg/State
UNKNOWN, UNCONFIGURED, INACTIVE, ACTIVE, FINALIZED = 0, 1, 2, 3, 4
CONFIGURING, CLEANINGUP, SHUTTINGDOWN, ACTIVATING, DEACTIVATING, ERRORPROCESSING = 10, 11, 12, 13, 14, 15
STATE_LABELS = {UNKNOWN: "unknown", UNCONFIGURED: "unconfigured", INACTIVE: "inactive", ACTIVE: "active",
                FINALIZED: "finalized", CONFIGURING: "configuring", CLEANINGUP: "cleaningup",
                SHUTTINGDOWN: "shuttingdown", ACTIVATING: "activating", DEACTIVATING: "deactivating",
                ERRORPROCESSING: "errorprocessing"}

# lifecycle_msgs/msg/Transition: the ones a client asks for, from a primary state through a transition
# state to the next primary state; the result transitions (ON_<X>_SUCCESS = 10 * X's step ...) close them.
CREATE, CONFIGURE, CLEANUP, ACTIVATE, DEACTIVATE = 0, 1, 2, 3, 4
UNCONFIGURED_SHUTDOWN, INACTIVE_SHUTDOWN, ACTIVE_SHUTDOWN, DESTROY = 5, 6, 7, 8
TRANSITIONS = {  # id: (label, from, through, to on success)
    CONFIGURE: ("configure", UNCONFIGURED, CONFIGURING, INACTIVE),
    CLEANUP: ("cleanup", INACTIVE, CLEANINGUP, UNCONFIGURED),
    ACTIVATE: ("activate", INACTIVE, ACTIVATING, ACTIVE),
    DEACTIVATE: ("deactivate", ACTIVE, DEACTIVATING, INACTIVE),
    UNCONFIGURED_SHUTDOWN: ("shutdown", UNCONFIGURED, SHUTTINGDOWN, FINALIZED),
    INACTIVE_SHUTDOWN: ("shutdown", INACTIVE, SHUTTINGDOWN, FINALIZED),
    ACTIVE_SHUTDOWN: ("shutdown", ACTIVE, SHUTTINGDOWN, FINALIZED),
}
# The result transitions out of each transition state: (success id, its goal), (failure id, its goal).
RESULTS = {CONFIGURING: ((10, INACTIVE), (11, UNCONFIGURED)), CLEANINGUP: ((20, UNCONFIGURED), (21, INACTIVE)),
           ACTIVATING: ((30, ACTIVE), (31, INACTIVE)), DEACTIVATING: ((40, INACTIVE), (41, ACTIVE)),
           SHUTTINGDOWN: ((50, FINALIZED), (51, FINALIZED))}
RESULT_LABELS = ("transition_success", "transition_failure")


def _state(state_id: int):
    return new_message("lifecycle_msgs/msg/State", id=state_id, label=STATE_LABELS[state_id])


def _transition(transition_id: int, label: str):
    return new_message("lifecycle_msgs/msg/Transition", id=transition_id, label=label)


def _description(transition_id: int, label: str, start: int, goal: int):
    return new_message("lifecycle_msgs/msg/TransitionDescription", transition=_transition(transition_id, label),
                       start_state=_state(start), goal_state=_state(goal))


class Lifecycle:
    """A node's lifecycle (see the module's docstring) on ``node``.

    Args:
        node: the :class:`fleet.ros2.Ros2Node` whose services these are.
        on_transition: ``on_transition(transition_id, goal_state) -> bool`` runs each requested
            transition's work (AMCL's ``on_configure``, ``on_activate``, ...): False, or raising
            (logged), fails it and the node returns to where it was (shutdown always ends
            finalized). Called on Zenoh's thread, one transition at a time.
        start: the primary state it starts in (``UNCONFIGURED`` under a lifecycle manager;
            ``ACTIVE`` for a node that brings itself up).

    Attributes:
        state: the current primary state's id (read it from any thread).
    """

    def __init__(self, node, *, on_transition: Callable[[int, int], bool], start: int = UNCONFIGURED):
        if start not in (UNCONFIGURED, INACTIVE, ACTIVE):
            raise ValueError(f"a lifecycle starts unconfigured, inactive or active, got {start!r}")
        self.state = start
        self._on_transition = on_transition
        self._lock = threading.Lock()
        self._events = node.publisher("~/transition_event", "lifecycle_msgs/msg/TransitionEvent")
        node.service("~/get_state", "lifecycle_msgs/srv/GetState", self._get_state)
        node.service("~/change_state", "lifecycle_msgs/srv/ChangeState", self._change_state)
        node.service("~/get_available_states", "lifecycle_msgs/srv/GetAvailableStates", self._available_states)
        node.service("~/get_available_transitions", "lifecycle_msgs/srv/GetAvailableTransitions",
                     self._available_transitions)
        node.service("~/get_transition_graph", "lifecycle_msgs/srv/GetAvailableTransitions", self._graph)

    @property
    def active(self) -> bool:
        return self.state == ACTIVE

    def trigger(self, transition_id: int) -> bool:
        """Runs transition ``transition_id`` (or the one of that label's id for this state, see
        :meth:`resolve`) from the current state; False if it is not one from here, or failed."""
        with self._lock:
            if transition_id not in TRANSITIONS or TRANSITIONS[transition_id][1] != self.state:
                return False
            label, start, through, goal = TRANSITIONS[transition_id]
            self._publish(transition_id, label, start, through)
            try:
                done = bool(self._on_transition(transition_id, goal))
            except Exception:  # noqa: BLE001 (a failed transition, as rclcpp's ERROR return)
                log.exception("the %s transition failed", label)
                done = False
            (success, _), (failure, back) = RESULTS[through]
            self.state = goal if done or through == SHUTTINGDOWN else back
            self._publish(success if done else failure, RESULT_LABELS[not done], through, self.state)
            return done

    def resolve(self, transition_id: int, label: str) -> int | None:
        """The transition a ChangeState request means: its id, or where the id is 0 (unset) its label
        from the current state (``shutdown`` is one label for three ids); None for none."""
        if transition_id:
            return transition_id
        for candidate, (name, start, _, _) in TRANSITIONS.items():
            if name == label and start == self.state:
                return candidate
        return None

    def _publish(self, transition_id: int, label: str, start: int, goal: int) -> None:
        self._events.publish(new_message(
            "lifecycle_msgs/msg/TransitionEvent", timestamp=time.time_ns(),
            transition=_transition(transition_id, label), start_state=_state(start), goal_state=_state(goal)))

    def _get_state(self, request):
        return new_message("lifecycle_msgs/srv/GetState_Response", current_state=_state(self.state))

    def _change_state(self, request):
        transition = self.resolve(int(request.transition.id), str(request.transition.label))
        done = transition is not None and self.trigger(transition)
        return new_message("lifecycle_msgs/srv/ChangeState_Response", success=done)

    def _available_states(self, request):
        states = [_state(s) for s in STATE_LABELS if s != UNKNOWN]
        return new_message("lifecycle_msgs/srv/GetAvailableStates_Response", available_states=states)

    def _available_transitions(self, request):
        state = self.state
        found = [_description(i, label, start, through) for i, (label, start, through, _) in TRANSITIONS.items()
                 if start == state]
        return new_message("lifecycle_msgs/srv/GetAvailableTransitions_Response", available_transitions=found)

    def _graph(self, request):
        found = [_description(i, label, start, through) for i, (label, start, through, _) in TRANSITIONS.items()]
        for through, results in RESULTS.items():
            found += [_description(i, RESULT_LABELS[k], through, goal) for k, (i, goal) in enumerate(results)]
        return new_message("lifecycle_msgs/srv/GetAvailableTransitions_Response", available_transitions=found)


# --- parameters ----------------------------------------------------------------------------------

# rcl_interfaces/msg/ParameterType, and the ParameterValue field of each type this supports.
NOT_SET, BOOL, INTEGER, DOUBLE, STRING = 0, 1, 2, 3, 4
VALUE_FIELDS = {BOOL: "bool_value", INTEGER: "integer_value", DOUBLE: "double_value", STRING: "string_value"}
PYTHON_TYPES = {BOOL: bool, INTEGER: int, DOUBLE: float, STRING: str}


@dataclass
class Parameter:
    """One parameter a node declares.

    ``apply(value)`` takes a new value on Zenoh's thread (it may raise ``ValueError`` to refuse
    it, the reason going back to the caller); ``low``/``high`` bound a number (rclcpp's ranges).
    """

    name: str
    value: Any
    description: str = ""
    read_only: bool = False
    low: float | None = None
    high: float | None = None
    apply: Callable[[Any], None] | None = None

    @property
    def type_id(self) -> int:
        return _type_id(self.value)


def _type_id(value) -> int:
    for type_id, kind in PYTHON_TYPES.items():
        if type(value) is kind:
            return type_id
    raise ValueError(f"a parameter is a bool, int, float or str, got {type(value).__name__}")


def _value_message(value):
    if value is None:
        return new_message("rcl_interfaces/msg/ParameterValue", type=NOT_SET)
    type_id = _type_id(value)
    return new_message("rcl_interfaces/msg/ParameterValue", type=type_id, **{VALUE_FIELDS[type_id]: value})


def _value_of(message):
    """The Python value of a ParameterValue; ValueError for a type this node has no parameter of."""
    type_id = int(message.type)
    if type_id not in VALUE_FIELDS:
        raise ValueError(f"parameter type {type_id} (arrays, bytes, unset) is not one of this node's")
    value = getattr(message, VALUE_FIELDS[type_id])
    return PYTHON_TYPES[type_id](value.item() if hasattr(value, "item") else value)


class Parameters:
    """A node's parameters and rclcpp's six parameter services on ``node`` (see the module's docstring).

    Args:
        node: the :class:`fleet.ros2.Ros2Node` whose services these are.
        parameters: what it declares; a set must keep each one's type and range, and a read-only
            one refuses every set (as rclcpp's descriptors say).
    """

    def __init__(self, node, parameters: list[Parameter]):
        self._parameters = {p.name: p for p in parameters}
        if len(self._parameters) != len(parameters):
            raise ValueError("parameter names repeat")
        for parameter in parameters:
            _type_id(parameter.value)  # a type this supports: refused here, not on a call
        self._lock = threading.Lock()
        node.service("~/list_parameters", "rcl_interfaces/srv/ListParameters", self._list)
        node.service("~/get_parameters", "rcl_interfaces/srv/GetParameters", self._get)
        node.service("~/set_parameters", "rcl_interfaces/srv/SetParameters", self._set)
        node.service("~/set_parameters_atomically", "rcl_interfaces/srv/SetParametersAtomically", self._set_atomically)
        node.service("~/describe_parameters", "rcl_interfaces/srv/DescribeParameters", self._describe)
        node.service("~/get_parameter_types", "rcl_interfaces/srv/GetParameterTypes", self._types)

    def __getitem__(self, name: str):
        return self._parameters[name].value

    def refusal(self, name: str, value) -> str | None:
        """Why ``name`` cannot be set to ``value`` (a Python value), or None."""
        parameter = self._parameters.get(name)
        if parameter is None:
            return f"no parameter {name!r}"
        if parameter.read_only:
            return f"parameter {name!r} is read-only"
        if type(value) is int and parameter.type_id == DOUBLE:
            value = float(value)  # rclcpp takes no int for a double either; ros2 param set sends "1" as int
        if type(value) is not type(parameter.value):
            return f"parameter {name!r} is a {type(parameter.value).__name__}, not a {type(value).__name__}"
        if isinstance(value, float) and not math.isfinite(value):
            return f"parameter {name!r} must be finite"
        low = -math.inf if parameter.low is None else parameter.low
        high = math.inf if parameter.high is None else parameter.high
        if isinstance(value, (int, float)) and not isinstance(value, bool) and not low <= value <= high:
            return f"parameter {name!r} must be within {low:g} .. {high:g}"
        return None

    def set(self, name: str, value) -> str | None:
        """Sets ``name`` to ``value`` (applied first where it has ``apply``); the reason it did not, or None."""
        with self._lock:
            if (reason := self.refusal(name, value)) is not None:
                return reason
            parameter = self._parameters[name]
            value = float(value) if parameter.type_id == DOUBLE else value
            try:
                if parameter.apply is not None:
                    parameter.apply(value)
            except ValueError as error:
                return f"parameter {name!r}: {error}"
            parameter.value = value
            return None

    def _list(self, request):
        prefixes, depth = [str(p) for p in request.prefixes], int(request.depth)
        names = []
        for name in sorted(self._parameters):
            for prefix in prefixes or [""]:
                rest = name if not prefix else name[len(prefix) + 1:] if name.startswith(prefix + ".") else None
                if rest is None and name == prefix:
                    rest = ""
                if rest is not None and (depth == 0 or rest.count(".") < depth):
                    names.append(name)
                    break
        found = sorted({name.rsplit(".", 1)[0] for name in names if "." in name})
        result = new_message("rcl_interfaces/msg/ListParametersResult", names=names, prefixes=found)
        return new_message("rcl_interfaces/srv/ListParameters_Response", result=result)

    def _get(self, request):
        values = [_value_message(self._parameters[n].value if n in self._parameters else None) for n in request.names]
        return new_message("rcl_interfaces/srv/GetParameters_Response", values=values)

    def _parsed(self, message) -> tuple[str, Any, str | None]:
        name = str(message.name)
        try:
            return name, _value_of(message.value), None
        except ValueError as error:
            return name, None, f"parameter {name!r}: {error}"

    def _result(self, reason: str | None):
        return new_message("rcl_interfaces/msg/SetParametersResult", successful=reason is None, reason=reason or "")

    def _set(self, request):
        results = []
        for message in request.parameters:
            name, value, reason = self._parsed(message)
            results.append(self._result(reason or self.set(name, value)))
        return new_message("rcl_interfaces/srv/SetParameters_Response", results=results)

    def _set_atomically(self, request):
        parsed = [self._parsed(message) for message in request.parameters]
        with self._lock:  # all or none: every one checked before any is set
            reason = next((r for _, _, r in parsed if r), None) or next(
                (r for name, value, _ in parsed if (r := self.refusal(name, value))), None)
        if reason is None:
            reason = next((r for name, value, _ in parsed if (r := self.set(name, value))), None)
        return new_message("rcl_interfaces/srv/SetParametersAtomically_Response", result=self._result(reason))

    def _describe(self, request):
        descriptors = []
        for name in request.names:
            parameter = self._parameters.get(str(name))
            fields = {"name": str(name), "type": NOT_SET}
            if parameter is not None:
                fields.update(type=parameter.type_id, description=parameter.description,
                              read_only=parameter.read_only)
                if parameter.low is not None and parameter.type_id == DOUBLE:
                    fields["floating_point_range"] = [new_message(
                        "rcl_interfaces/msg/FloatingPointRange", from_value=float(parameter.low),
                        to_value=float(parameter.high), step=0.0)]
                elif parameter.low is not None and parameter.type_id == INTEGER:
                    fields["integer_range"] = [new_message(
                        "rcl_interfaces/msg/IntegerRange", from_value=int(parameter.low),
                        to_value=int(parameter.high), step=0)]
            descriptors.append(new_message("rcl_interfaces/msg/ParameterDescriptor", **fields))
        return new_message("rcl_interfaces/srv/DescribeParameters_Response", descriptors=descriptors)

    def _types(self, request):
        import numpy as np

        types = [self._parameters[n].type_id if n in self._parameters else NOT_SET for n in request.names]
        return new_message("rcl_interfaces/srv/GetParameterTypes_Response", types=np.array(types, np.uint8))

