"""ROS 2 over Zenoh without ROS 2: the rmw_zenoh protocol (ROS 2 Jazzy's native Zenoh middleware).

A ROS 2 robot running ``rmw_zenoh_cpp`` joins the fleet's Zenoh network directly, no bridge: this
module speaks its protocol, as ``docs/design.md`` of ros2/rmw_zenoh specifies it.

Data ("Topic and Service name mapping to Zenoh key expressions")::

    <domain_id>/<fully qualified topic name, its leading / left out>/<DDS type name>/<type hash>
    0/robot_7/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc97dc7...

The topic keeps its inner slashes (rmw_zenoh strips only a leading and a trailing one); the DDS
type name of ``pkg/msg/Type`` is ``pkg::msg::dds_::Type_``; the hash is the type's RIHS01
(REP-2011, of the Jazzy definitions: :data:`MESSAGE_TYPES`). The payload is the message in CDR,
little-endian, with its 4-byte encapsulation header (:func:`serialize`).

Each publication's attachment ("Publishers"): the sequence number (int64, little-endian), the
source timestamp (Unix ns, int64, little-endian), one byte with the GID's length (16) and the
publisher's 16-byte GID: 33 bytes (:class:`Attachment`). Numbers start at 1, as rmw_zenoh's do.

Discovery ("Graph Cache"): every node, publisher and subscription holds a liveliness token::

    @ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node name>
    @ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/MP|MS/<enclave>/<namespace>/<node name>/<topic>/<DDS type name>/<type hash>/<qos>

where a name is mangled by replacing each ``/`` by ``%`` (an unset enclave or the root namespace is
``%``), ``zid`` is the Zenoh session's id as Zenoh prints it, and node and entity ids count from 0
in each session. ``qos`` is rmw_zenoh's compact form (``qos_to_keyexpr`` in its
``liveliness_utils.cpp``: the doc leaves it to the code)::

    <reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>

each field empty where it equals rmw_zenoh's default (reliable, volatile, keep last, depth 42,
infinite durations, automatic liveliness), the numbers those of rmw's enums: reliable 1, best
effort 2; transient local 1, volatile 2; keep last 1, keep all 2. Ours (:data:`DEFAULT_QOS`) is
``::,10:,:,:,,``: reliable, volatile, keep the last 10 (rclcpp's ``create_publisher(topic, 10)``).

A publisher's GID is rmw_zenoh's: the XXH3-128 hash of its liveliness token's key expression,
its low 64 bits then its high 64 bits, each little-endian (``Entity``'s constructor in
rmw_zenoh's ``liveliness_utils.cpp``). Transient local, both ways, as rmw_zenoh's
``PublisherData`` and ``SubscriptionData`` declare it (Zenoh's advanced publisher with a cache of
``depth`` samples, publisher detection and a sporadic 0.5 s heartbeat; the advanced subscriber
with history from late publishers and heartbeat recovery).

Services ("Services" in the design doc): a server is a queryable of the service's key (a topic's
form, with the service's type, ``pkg::srv::dds_::Name_``, and its hash) taking complete queries,
and an ``SS`` token; a client an ``SC`` token, each call a query with the request and an
attachment as a publication's (the call's sequence number, time, the client's GID); the reply
carries the same sequence number and client GID (:class:`Ros2Service`, :class:`Ros2Client`).
:class:`Lifecycle` and :class:`Parameters` are a managed node's services on top
(``lifecycle``: the states and transitions). What rmw_zenoh does that this does not: actions,
the type description service, ``/parameter_events``.

Logs: :meth:`fleet.logs.LogWriter.write_ros2` adds ROS 2 channels to a robot's MCAP log;
:func:`read_ros2_log` reads them back and :func:`export_ros2_bag` copies them to a file that
``ros2 bag`` and rosbags read (neither reads a file that also holds the JSON channels).

Messages are rosbags' classes of the Jazzy type store; builders (:func:`odometry`, ...) and readers
(:func:`odometry_of`, ...) convert them to and from this project's planar poses: x, y in metres,
yaw in radians about z, REP-103 frames.
"""

from __future__ import annotations

import itertools
import logging
import re
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable

from fleet import _ros2_lifecycle as lifecycle
from fleet._ros2_lifecycle import Lifecycle, Parameters
from fleet._ros2_log import export_ros2_bag, read_ros2_log
from fleet._ros2_messages import (MESSAGE_TYPES, ROS_DISTRO, SERVICE_TYPES, USED_TYPES, camera_info, camera_of,
                                  clock, compressed_image, dds_type_name, deserialize, image_mono8, image_of,
                                  message_definition, new_message, occupancy_grid, occupancy_grid_of, odometry,
                                  odometry_of, pose_array, pose_of, pose_with_covariance, rigid_transforms_of,
                                  ros_type_name, serialize, stamp, time_ns_of, transform, transform_of, twist,
                                  type_hash, yaw_of_quaternion)

__all__ = [
    "DEFAULT_DOMAIN", "DEFAULT_QOS", "MESSAGE_TYPES", "ROS_DISTRO", "SERVICE_QOS", "SERVICE_TYPES", "USED_TYPES",
    "Attachment", "Lifecycle", "Parameters", "Ros2Client", "Ros2Node", "Ros2Publisher", "Ros2Service",
    "Ros2Subscription", "camera_info", "camera_of", "clock", "compressed_image", "dds_type_name",
    "decode_attachment", "deserialize", "encode_attachment", "endpoint_token", "export_ros2_bag", "image_mono8",
    "image_of", "lifecycle", "message_definition", "namespace_of", "new_message", "node_token", "occupancy_grid",
    "occupancy_grid_of", "odometry", "odometry_of", "parse_token", "pose_array", "pose_of", "pose_with_covariance",
    "qos_key", "qualify", "read_ros2_log", "rigid_transforms_of", "ros_type_name", "serialize", "stamp",
    "time_ns_of", "topic_key", "transform", "transform_of", "twist", "type_hash", "yaw_of_quaternion",
]

log = logging.getLogger(__name__)

DEFAULT_DOMAIN = 0
MAX_DOMAIN = 2**31 - 1
ADMIN_SPACE = "@ros2_lv"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")  # node, publisher, subscription, service server, client
GID_BYTES = 16  # RMW_GID_STORAGE_SIZE
_ATTACHMENT = struct.Struct("<qqB")

# --- names -------------------------------------------------------------------------------------------
# ROS 2 names ("Topic and Service Names" design article): tokens of letters, digits and underscores,
# not starting with a digit, no "__"; a namespace or fully qualified name starts with "/".

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _check_tokens(name: str, what: str) -> None:
    tokens = name.strip("/").split("/") if name != "/" else []
    for token in tokens:
        if not _TOKEN.match(token) or "__" in token:
            raise ValueError(f"{what} {name[:80]!r} is not a ROS 2 name (tokens of A-Z a-z 0-9 _, not starting "
                             "with a digit, no '__', separated by single '/')")


def _fully_qualified(name: str, what: str = "topic") -> str:
    if not isinstance(name, str) or not name.startswith("/") or name == "/" or name.endswith("/"):
        raise ValueError(f"a fully qualified {what} starts with '/' and does not end with one, got {name!r}")
    _check_tokens(name, what)
    return name


def _namespace(namespace: str) -> str:
    if not isinstance(namespace, str) or not namespace.startswith("/") or (namespace != "/" and namespace.endswith("/")):
        raise ValueError(f"a namespace is '/' or starts with '/' and does not end with one, got {namespace!r}")
    _check_tokens(namespace, "namespace")
    return namespace


def _node_name(name: str) -> str:
    if not isinstance(name, str) or not _TOKEN.match(name) or "__" in name:
        raise ValueError(f"a node name is one token of A-Z a-z 0-9 _ not starting with a digit, got {name!r}")
    return name


def namespace_of(robot_id: str) -> str:
    """The default namespace of a robot: ``/`` + its id, what ROS names refuse (``-``, ``.``, ``__``, a
    leading digit) made ``_``: ``robot-0`` -> ``/robot_0``. (``vgm agent --source ros2`` puts its node
    there, and ``vgm secure-config`` gives the robot's certificate that namespace's keys.)"""
    name = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", robot_id))
    return "/" + ("_" + name if name[:1].isdigit() else name)


def qualify(namespace: str, name: str) -> str:
    """The fully qualified name of topic ``name`` in ``namespace``: ``("/robot_7", "odom")`` ->
    ``"/robot_7/odom"``; an absolute ``name`` stays as it is. Private (``~``) and substituted
    (``{node}``) names are not supported."""
    _namespace(namespace)
    if not isinstance(name, str) or not name:
        raise ValueError(f"a topic name is a non-empty string, got {name!r}")
    if name.startswith("/"):
        return _fully_qualified(name)
    return _fully_qualified(namespace.rstrip("/") + "/" + name)


def _domain(domain: int) -> int:
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN:
        raise ValueError(f"a ROS domain id is an integer 0 .. {MAX_DOMAIN}, got {domain!r}")
    return domain


def topic_key(topic: str, type_name: str, *, domain: int = DEFAULT_DOMAIN) -> str:
    """The Zenoh key of ``topic`` (fully qualified, e.g. ``/robot_7/odom``) carrying ``type_name``."""
    topic = _fully_qualified(topic)
    return f"{_domain(domain)}/{topic.strip('/')}/{dds_type_name(type_name)}/{type_hash(type_name)}"


# --- attachments -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to each publication: the publisher's sequence number, when it sent it
    (Unix ns) and its GID."""

    sequence_number: int
    source_timestamp_ns: int
    source_gid: bytes


def encode_attachment(attachment: Attachment) -> bytes:
    """The 33 bytes of an attachment (see the module doc)."""
    gid = bytes(attachment.source_gid)
    if len(gid) != GID_BYTES:
        raise ValueError(f"a GID is {GID_BYTES} bytes, got {len(gid)}")
    try:
        return _ATTACHMENT.pack(attachment.sequence_number, attachment.source_timestamp_ns, GID_BYTES) + gid
    except struct.error as error:
        raise ValueError(f"attachment numbers must fit int64: {error}") from None


def decode_attachment(data: bytes | bytearray | memoryview) -> Attachment:
    """The attachment in ``data``; ValueError when it is not one."""
    data = bytes(data)
    if len(data) != _ATTACHMENT.size + GID_BYTES:
        raise ValueError(f"an rmw_zenoh attachment is {_ATTACHMENT.size + GID_BYTES} bytes, got {len(data)}")
    sequence_number, source_timestamp_ns, gid_length = _ATTACHMENT.unpack_from(data)
    if gid_length != GID_BYTES:
        raise ValueError(f"an attachment's GID length must be {GID_BYTES}, got {gid_length}")
    return Attachment(sequence_number, source_timestamp_ns, data[_ATTACHMENT.size:])


# --- liveliness tokens -------------------------------------------------------------------------------

_QOS_DEFAULTS = {"reliability": "reliable", "durability": "volatile", "history": "keep_last", "depth": 42}
_RELIABILITY = {"0": "system_default", "1": "reliable", "2": "best_effort", "3": "unknown", "4": "best_available"}
_DURABILITY = {"0": "system_default", "1": "transient_local", "2": "volatile", "3": "unknown", "4": "best_available"}
_HISTORY = {"0": "system_default", "1": "keep_last", "2": "keep_all", "3": "unknown"}
# r:d:h,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns (ASCII digits; a depth fits 64 bits)
_QOS = re.compile(r"^([0-9]*):([0-9]*):([0-9]*),([0-9]{0,20}):" + r"([0-9]*),([0-9]*):" * 2
                  + r"([0-9]*),([0-9]*),([0-9]*)$")


def qos_key(*, depth: int = 10, best_effort: bool = False, transient_local: bool = False,
            keep_all: bool = False) -> str:
    """The compact QoS of a token (see the module doc); the rest (deadline, lifespan, liveliness) default."""
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
        raise ValueError(f"a QoS depth is an integer >= 0, got {depth!r}")
    reliability = "2" if best_effort else ""
    durability = "1" if transient_local else ""
    history = "2" if keep_all else ""
    return f"{reliability}:{durability}:{history},{depth if depth != 42 else ''}:,:,:,,"


DEFAULT_QOS = qos_key(depth=10)


def _qos_profile(qos: str) -> dict:
    match = _QOS.match(qos)
    if match is None:
        raise ValueError(f"not an rmw_zenoh QoS (r:d:h,depth:s,ns:s,ns:l,s,ns): {qos[:80]!r}")
    reliability, durability, history, depth = match.group(1, 2, 3, 4)
    try:
        return {"reliability": _RELIABILITY[reliability] if reliability else _QOS_DEFAULTS["reliability"],
                "durability": _DURABILITY[durability] if durability else _QOS_DEFAULTS["durability"],
                "history": _HISTORY[history] if history else _QOS_DEFAULTS["history"],
                "depth": int(depth) if depth else _QOS_DEFAULTS["depth"]}
    except KeyError as error:
        raise ValueError(f"unknown QoS policy value {error} in {qos[:80]!r}") from None


def _mangle(name: str) -> str:
    return name.replace("/", "%") if name else "%"


def _demangle(name: str) -> str:
    return name.replace("%", "/")


def _zid(zid: str) -> str:
    if not isinstance(zid, str) or not re.fullmatch(r"[0-9a-f]{1,32}", zid):
        raise ValueError(f"a Zenoh id is 1-32 lowercase hex digits, got {zid!r}")
    return zid


def _entity_id(value: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{what} is an integer >= 0, got {value!r}")
    return value


def _enclave(enclave: str) -> str:
    """An SROS enclave (a path like a namespace); "" and rcl's default "/" mean none (mangled "%")."""
    return "" if enclave in ("", "/") else _namespace(enclave)


def _node_part(kind: str, domain: int, zid: str, node_id: int, entity_id: int, enclave: str, namespace: str,
               name: str) -> str:
    return "/".join([ADMIN_SPACE, str(_domain(domain)), _zid(zid), str(_entity_id(node_id, "a node id")),
                     str(_entity_id(entity_id, "an entity id")), kind, _mangle(_enclave(enclave)),
                     _mangle(_namespace(namespace)), _node_name(name)])


def node_token(*, domain: int, zid: str, node_id: int, namespace: str, name: str, enclave: str = "") -> str:
    """The liveliness token of a node (its id repeated as its entity id, as rmw_zenoh does)."""
    return _node_part("NN", domain, zid, node_id, node_id, enclave, namespace, name)


def endpoint_token(*, kind: str, domain: int, zid: str, node_id: int, entity_id: int, namespace: str,
                   node_name: str, topic: str, type_name: str, qos: str = DEFAULT_QOS, enclave: str = "") -> str:
    """The liveliness token of a publisher (``kind`` ``MP``) or subscription (``MS``) of ``topic``, or of a
    service server (``SS``) or client (``SC``) of the service ``topic`` (fully qualified)."""
    if kind not in ("MP", "MS", "SS", "SC"):
        raise ValueError(f"an endpoint is 'MP' (publisher), 'MS' (subscription), 'SS' (service) or 'SC' (client), "
                         f"got {kind!r}")
    _qos_profile(qos)
    return "/".join([_node_part(kind, domain, zid, node_id, entity_id, enclave, namespace, node_name),
                     _mangle(_fully_qualified(topic)), dds_type_name(type_name), type_hash(type_name), qos])


def parse_token(key: str) -> dict:
    """The fields of a liveliness token: ``kind``, ``domain``, ``zid``, ``node_id``, ``entity_id``,
    ``enclave``, ``namespace``, ``node_name`` (demangled: an unset enclave and the root namespace
    read ``/``, as rmw_zenoh reads them); and for ``MP``, ``MS``, ``SS``, ``SC`` also ``topic`` (the
    fully qualified topic or service), ``dds_type_name``, ``type_name`` (``pkg/msg/Type``),
    ``type_hash``, ``qos`` (the compact string) and ``qos_profile`` (``reliability``,
    ``durability``, ``history``, ``depth``). Types of other distributions parse too.

    Raises:
        ValueError: ``key`` is not a token of that grammar.
    """
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or not all(parts):
        raise ValueError(f"not an rmw_zenoh liveliness token: {str(key)[:120]!r}")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise ValueError(f"unknown entity kind {kind[:8]!r}; one of {', '.join(ENTITY_KINDS)}")
    if len(parts) != (9 if kind == "NN" else 13):
        raise ValueError(f"a {kind} token has {9 if kind == 'NN' else 13} parts, got {len(parts)}")
    if not all(re.fullmatch(r"[0-9]{1,20}", parts[i]) for i in (1, 3, 4)):  # ids are at most 64-bit
        raise ValueError(f"domain, node and entity ids are decimal numbers: {str(key)[:120]!r}")
    fields = {"kind": kind, "domain": _domain(int(parts[1])), "zid": parts[2], "node_id": int(parts[3]),
              "entity_id": int(parts[4]), "enclave": _demangle(parts[6]), "namespace": _demangle(parts[7]),
              "node_name": _demangle(parts[8])}
    if kind == "NN":
        return fields
    dds_name, hash_text = _demangle(parts[10]), _demangle(parts[11])
    if not re.fullmatch(r"RIHS01_[0-9a-f]{64}", hash_text):
        raise ValueError(f"not an RIHS01 type hash: {hash_text[:80]!r}")
    return {**fields, "topic": _demangle(parts[9]), "dds_type_name": dds_name, "type_name": ros_type_name(dds_name),
            "type_hash": hash_text, "qos": parts[12], "qos_profile": _qos_profile(parts[12])}


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity of liveliness token ``token``."""
    import xxhash  # only the ROS 2 side needs it

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_BYTES, "little")  # low64, then high64


# --- a node on a Zenoh session -------------------------------------------------------------------------

_ids_lock = threading.Lock()
_next_ids: dict[str, itertools.count] = {}


def _next_entity_id(zid: str) -> int:
    """The next node or entity id of the session ``zid``: one counter per session from 0, as rmw_zenoh's context."""
    with _ids_lock:
        return next(_next_ids.setdefault(zid, itertools.count()))


# A reliable transient-local publisher's heartbeat, for its late subscribers to detect a missed last
# sample (rmw_zenoh's SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD, sporadic: only when it changed).
TRANSIENT_LOCAL_HEARTBEAT_S = 0.5


class Ros2Publisher:
    """Publishes ``type_name`` messages on one topic; made by :meth:`Ros2Node.publisher`.

    Transient local (a latched topic: ``amcl_pose``, ``/map``) is rmw_zenoh's: a Zenoh advanced
    publisher that keeps its last ``depth`` samples for subscribers that join later, can be
    detected by them, and sends a sporadic heartbeat so that they notice a missed last sample.
    """

    def __init__(self, node: "Ros2Node", topic: str, type_name: str, *, depth: int = 10,
                 transient_local: bool = False):
        self.topic, self.type_name, self.transient_local = topic, type_name, transient_local
        self.key = topic_key(topic, type_name, domain=node.domain)
        self.token_key = endpoint_token(kind="MP", domain=node.domain, zid=node.zid, node_id=node.node_id,
                                        entity_id=_next_entity_id(node.zid), namespace=node.namespace,
                                        node_name=node.name, topic=topic, type_name=type_name, enclave=node.enclave,
                                        qos=qos_key(depth=depth, transient_local=transient_local))
        self.gid = gid_of(self.token_key)
        self._lock = threading.Lock()
        self._sequence = 0
        if transient_local:
            import zenoh.ext

            self._publisher = zenoh.ext.declare_advanced_publisher(
                node.session, self.key, cache=zenoh.ext.CacheConfig(max_samples=max(1, depth)), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=None, sporadic_heartbeat=TRANSIENT_LOCAL_HEARTBEAT_S))
        else:
            self._publisher = node.session.declare_publisher(self.key)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def publish(self, message, *, time_ns: int | None = None) -> Attachment:
        """Serializes and sends ``message``; ``time_ns`` is the source timestamp (default: now).
        Returns the attachment sent."""
        payload = serialize(message, self.type_name)
        with self._lock:  # numbers in the order the messages leave
            self._sequence += 1
            attachment = Attachment(self._sequence, time.time_ns() if time_ns is None else int(time_ns), self.gid)
            self._publisher.put(payload, attachment=encode_attachment(attachment))
        return attachment

    def close(self) -> None:
        for entity in (self._token, self._publisher):
            entity.undeclare()


class Ros2Subscription:
    """Receives ``type_name`` messages of one topic; made by :meth:`Ros2Node.subscribe`.

    Transient local is rmw_zenoh's: a Zenoh advanced subscriber that asks the topic's
    transient-local publishers, also those that appear later, for their last ``depth`` samples,
    and recovers a missed last sample from their heartbeats.
    """

    def __init__(self, node: "Ros2Node", topic: str, type_name: str, callback: Callable, *, depth: int = 10,
                 transient_local: bool = False):
        self.topic, self.type_name, self.transient_local = topic, type_name, transient_local
        self.key = topic_key(topic, type_name, domain=node.domain)
        self.token_key = endpoint_token(kind="MS", domain=node.domain, zid=node.zid, node_id=node.node_id,
                                        entity_id=_next_entity_id(node.zid), namespace=node.namespace,
                                        node_name=node.name, topic=topic, type_name=type_name, enclave=node.enclave,
                                        qos=qos_key(depth=depth, transient_local=transient_local))
        self._node, self._callback = node, callback
        if transient_local:
            import zenoh.ext

            self._subscriber = zenoh.ext.declare_advanced_subscriber(
                node.session, self.key, self._on_sample, subscriber_detection=True,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=max(1, depth)),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True))
        else:
            self._subscriber = node.session.declare_subscriber(self.key, self._on_sample)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def _on_sample(self, sample) -> None:
        # Zenoh's thread: nothing may be raised into it. A sample that is not this message is counted.
        try:
            message = deserialize(sample.payload.to_bytes(), self.type_name)
            attachment = None if sample.attachment is None else decode_attachment(sample.attachment.to_bytes())
        except ValueError as error:
            self._node._bad_sample(f"{self.topic}: {error}")
            return
        try:
            self._callback(message, attachment)
        except Exception:  # noqa: BLE001 (the callback's bug must not end the subscription)
            self._node.callback_errors += 1
            log.exception("%s: the callback of %s failed", self._node.name, self.topic)

    def close(self) -> None:
        for entity in (self._token, self._subscriber):
            entity.undeclare()


# rmw_qos_profile_services_default: reliable, volatile, keep the last 10.
SERVICE_QOS = qos_key(depth=10)


class Ros2Service:
    """Serves ``type_name`` (``pkg/srv/Name``) on one service name; made by :meth:`Ros2Node.service`.

    rmw_zenoh's service server: a queryable on the service's key (as a topic's, with the service's
    type name and hash) that takes complete queries, and an ``SS`` token. A request's attachment
    is the client's (its sequence number, time and GID); the reply's carries the same sequence
    number and client GID with the server's time, which is how the client pairs them.
    ``handler(request)`` returns the response; it runs on Zenoh's thread. A request that does not
    decode, or whose handler raises, gets an error reply saying why (counted on the node).
    """

    def __init__(self, node: "Ros2Node", name: str, type_name: str, handler: Callable):
        self.name, self.type_name = name, type_name
        self.request_type, self.response_type = f"{type_name}_Request", f"{type_name}_Response"
        self.key = topic_key(name, type_name, domain=node.domain)
        self.token_key = endpoint_token(kind="SS", domain=node.domain, zid=node.zid, node_id=node.node_id,
                                        entity_id=_next_entity_id(node.zid), namespace=node.namespace,
                                        node_name=node.name, topic=name, type_name=type_name, enclave=node.enclave,
                                        qos=SERVICE_QOS)
        self.requests = 0
        self._node, self._handler = node, handler
        self._queryable = node.session.declare_queryable(self.key, self._on_query, complete=True)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def _on_query(self, query) -> None:
        # Zenoh's thread: nothing may be raised into it.
        try:
            if query.attachment is None:
                raise ValueError("a service request carries an attachment (sequence number, time, client GID)")
            attachment = decode_attachment(query.attachment.to_bytes())
            request = deserialize(b"" if query.payload is None else query.payload.to_bytes(), self.request_type)
        except ValueError as error:
            self._node._bad_sample(f"{self.name}: {error}")
            query.reply_err(f"{self.name}: bad request: {error}")
            return
        self.requests += 1
        try:
            payload = serialize(self._handler(request), self.response_type)
        except Exception as error:  # noqa: BLE001 (the handler's bug must not end the service)
            self._node.callback_errors += 1
            log.exception("%s: the handler of %s failed", self._node.name, self.name)
            query.reply_err(f"{self.name} failed: {error}")
            return
        reply = Attachment(attachment.sequence_number, time.time_ns(), attachment.source_gid)
        query.reply(self.key, payload, attachment=encode_attachment(reply))

    def close(self) -> None:
        for entity in (self._token, self._queryable):
            entity.undeclare()


class Ros2Client:
    """Calls ``type_name`` (``pkg/srv/Name``) on one service name; made by :meth:`Ros2Node.client`.

    rmw_zenoh's service client: an ``SC`` token, and each call a query of the service's key
    (all complete queryables, no consolidation) carrying the request and an attachment with the
    call's sequence number (from 1), its time and the client's GID (:func:`gid_of` of its token).
    """

    def __init__(self, node: "Ros2Node", name: str, type_name: str):
        import zenoh

        self.name, self.type_name = name, type_name
        self.request_type, self.response_type = f"{type_name}_Request", f"{type_name}_Response"
        self.key = topic_key(name, type_name, domain=node.domain)
        self.token_key = endpoint_token(kind="SC", domain=node.domain, zid=node.zid, node_id=node.node_id,
                                        entity_id=_next_entity_id(node.zid), namespace=node.namespace,
                                        node_name=node.name, topic=name, type_name=type_name, enclave=node.enclave,
                                        qos=SERVICE_QOS)
        self.gid = gid_of(self.token_key)
        self._zenoh, self._session = zenoh, node.session
        self._lock = threading.Lock()
        self._sequence = 0
        self._token = node.session.liveliness().declare_token(self.token_key)

    def call(self, request, *, timeout_s: float = 5.0):
        """The service's response to ``request``.

        Raises:
            TimeoutError: no server answered within ``timeout_s``.
            ValueError: the request is not the service's, or the server answered with an error or
                with what is not the response (its reply's attachment checked too).
        """
        payload = serialize(request, self.request_type)
        with self._lock:
            self._sequence += 1
            sequence = self._sequence
        attachment = encode_attachment(Attachment(sequence, time.time_ns(), self.gid))
        errors = []
        replies = self._session.get(self.key, payload=payload, attachment=attachment, timeout=timeout_s,
                                    target=self._zenoh.QueryTarget.ALL_COMPLETE,
                                    consolidation=self._zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is None:
                errors.append(reply.err.payload.to_string())
                continue
            sample = reply.ok
            if sample.attachment is None:
                errors.append("a reply without an attachment")
                continue
            answer = decode_attachment(sample.attachment.to_bytes())
            if (answer.sequence_number, answer.source_gid) != (sequence, self.gid):
                errors.append(f"a reply to call {answer.sequence_number} of another client, not to call {sequence}")
                continue
            return deserialize(sample.payload.to_bytes(), self.response_type)
        if errors:
            raise ValueError(f"{self.name}: {'; '.join(errors)}")
        raise TimeoutError(f"{self.name}: no {self.type_name} server answered within {timeout_s:g} s")

    def close(self) -> None:
        self._token.undeclare()


class Ros2Node:
    """A ROS 2 node on an open Zenoh session (:func:`fleet.net.open_session`), no ROS 2 installed.

    ROS 2 tools see it (``ros2 node list``, ``ros2 topic info -v``) through its liveliness tokens;
    its publishers and subscriptions talk to rmw_zenoh's. Topics may be relative (``odom``: in the
    node's namespace) or fully qualified (``/tf``). Close it (or the session) to leave the graph.

    Attributes:
        bad_samples: received samples that were not the topic's message (dropped), and
            ``last_bad_reason`` why the last one was not.
        callback_errors: subscription callbacks that raised (logged).
    """

    def __init__(self, session, name: str, *, namespace: str = "/", domain: int = DEFAULT_DOMAIN, enclave: str = ""):
        self.session = session
        self.name, self.namespace, self.domain = _node_name(name), _namespace(namespace), _domain(domain)
        self.enclave = _enclave(enclave)
        self.zid = str(session.info.zid())
        self.node_id = _next_entity_id(self.zid)
        self.token_key = node_token(domain=domain, zid=self.zid, node_id=self.node_id, namespace=namespace,
                                    name=name, enclave=self.enclave)
        self.bad_samples, self.last_bad_reason, self.callback_errors = 0, "", 0
        self._lock = threading.Lock()
        self._entities: list[Ros2Publisher | Ros2Subscription | Ros2Service | Ros2Client] = []
        self._token = session.liveliness().declare_token(self.token_key)
        self._closed = False

    def _bad_sample(self, reason: str) -> None:
        with self._lock:
            self.bad_samples += 1
            self.last_bad_reason = reason
        log.debug("%s: dropped a sample: %s", self.name, reason)

    def _add(self, entity):
        with self._lock:
            if self._closed:
                entity.close()
                raise ValueError(f"node {self.name} is closed")
            self._entities.append(entity)
        return entity

    def qualify(self, name: str) -> str:
        """The fully qualified name of ``name``: relative names are in the node's namespace, private ones
        (``~/get_state``) under the node (``<namespace>/<node>/get_state``)."""
        if isinstance(name, str) and name.startswith("~/"):
            return qualify(self.namespace, f"{self.name}/{name[2:]}")
        return qualify(self.namespace, name)

    def publisher(self, topic: str, type_name: str, *, depth: int = 10, transient_local: bool = False) -> Ros2Publisher:
        """A reliable, keep-last ``depth`` publisher of ``type_name`` on ``topic`` (relative names
        in the node's namespace); ``transient_local``: its last ``depth`` messages reach
        subscriptions that join later (a latched topic)."""
        return self._add(Ros2Publisher(self, self.qualify(topic), type_name, depth=depth,
                                       transient_local=transient_local))

    def subscribe(self, topic: str, type_name: str, callback: Callable, *, depth: int = 10,
                  transient_local: bool = False) -> Ros2Subscription:
        """Calls ``callback(message, attachment)`` on Zenoh's thread for each ``type_name`` message on
        ``topic``; ``attachment`` is None when the sender attached none. Samples that do not decode
        are counted in :attr:`bad_samples` and dropped. ``transient_local``: also the last
        ``depth`` messages that transient-local publishers sent before (``/tf_static``, ``/map``)."""
        return self._add(Ros2Subscription(self, self.qualify(topic), type_name, callback, depth=depth,
                                          transient_local=transient_local))

    def service(self, name: str, type_name: str, handler: Callable) -> Ros2Service:
        """Serves ``type_name`` (``pkg/srv/Name``) on ``name`` (relative or private names as
        :meth:`qualify`): ``handler(request)`` returns the response, on Zenoh's thread."""
        return self._add(Ros2Service(self, self.qualify(name), type_name, handler))

    def client(self, name: str, type_name: str) -> Ros2Client:
        """A client of service ``name`` of type ``type_name``: :meth:`Ros2Client.call`."""
        return self._add(Ros2Client(self, self.qualify(name), type_name))

    def close(self) -> None:
        """Undeclares every publisher, subscription and token of the node (again: nothing)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for entity in entities:
            entity.close()
        self._token.undeclare()

    def __enter__(self) -> "Ros2Node":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
