"""A ROS 2 robot over rmw_zenoh, without a bridge: its topics in, the fused pose and ``map -> odom`` out.

rmw_zenoh carries ROS 2 over Zenoh natively, so the agent's own Zenoh session joins the
robot's ROS graph as a node (:class:`fleet.ros2.Ros2Node`, default ``vgm_localization``) in
the robot's namespace. :class:`Ros2Link` is that node for one robot:

* in: ``/tf_static`` (the camera's yaw and pitch on the base, :func:`camera_mount`), ``<ns>/odom``
  (nav_msgs/Odometry, or another topic: ``odom_topic``; its twist feeds the EKF at its stamp, its
  pose is ``odom -> base_link``), ``<ns>/camera/image_raw`` (sensor_msgs/Image) and
  ``.../image_raw/compressed`` (CompressedImage), ``<ns>/camera/camera_info`` (the intrinsics
  and distortion; frames before the first one are dropped and counted) and ``<ns>/initialpose``
  (a pose hint: the filter restarts there, :func:`restart_at`; in the robot's namespace, as a
  multi-robot Nav2 has it, so that no other robot's or node's hint restarts this one: the global
  ``/initialpose`` only where ``initial_pose_topic`` says so);
* out, each time the runner publishes the fused pose (its control rate, 10 Hz):
  ``<ns>/amcl_pose`` (PoseWithCovarianceStamped in ``map``, the EKF's x/y/yaw covariance in
  the 6 x 6; transient local, depth 1, as nav2_amcl's) and ``/tf`` (``map -> odom``, REP-105:
  ``map -> odom = map -> base_link * inverse(odom -> base_link)``, with the latest Odometry's
  pose); once, latched, ``/map`` (the fleet map's occupancy as nav_msgs/OccupancyGrid, for Nav2's
  costmaps); while searching, the hypotheses on ``<ns>/particlecloud`` (geometry_msgs/PoseArray);
  with ``search_turn``, turns in place on ``<ns>/cmd_vel`` while the agent searches. Topics and
  frames are options; ``use_sim_time`` follows ``/clock``;
* services, as a Nav2 localizer's: the node's lifecycle (``~/get_state``, ``~/change_state``, ...;
  it brings itself up unless ``autostart`` is off, and takes and publishes nothing unless active),
  its parameters (``~/get_parameters``, ``~/set_parameters``, ...: AMCL's names where AMCL has the
  setting), and AMCL's ``<ns>/reinitialize_global_localization`` (the agent searches the whole map
  again) and ``<ns>/request_nomotion_update`` (the next frame is looked at at once).

It hands decoded values to :class:`robot_agent._sources.Ros2Source` (frames as arrays, to be
made gray at the calibration's size there). Stamps are Unix ns, as every source's; a hint stamped
0 (``ros2 topic pub`` sends it so) is stamped when it came. What no real robot sends is refused
and counted (:mod:`._ranges`): a CameraInfo that is not a real pinhole camera of a size the agent
can take (every frame is resized to it), an Odometry whose pose or twist is beyond the wire's
bounds (``map -> odom`` is composed with its pose).
"""

from __future__ import annotations

import collections
import logging
import math
import time

import numpy as np

from fleet import ros2
from fleet.nav2_map import occupancy2grid
from fleet.panorama import compose_pose, invert_pose

from ._query import MOUNT_HEIGHT_TOLERANCE_M, Camera
from ._ranges import covariance_refusal, pose_refusal, twist_refusal

log = logging.getLogger(__name__)

NODE_NAME = "vgm_localization"
IMAGE_TOPIC = "camera/image_raw"  # relative: in the robot's namespace
ODOM_TOPIC = "odom"
TOPICS_IN = {"odom": "nav_msgs/msg/Odometry", "camera_info": "sensor_msgs/msg/CameraInfo",
             "image": "sensor_msgs/msg/Image", "compressed": "sensor_msgs/msg/CompressedImage",
             "initial_pose": "geometry_msgs/msg/PoseWithCovarianceStamped"}
POSE_TOPIC, POSE_TYPE = "amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped"  # AMCL's name: Nav2 knows it
# The hypotheses while searching, as the PoseArray that AMCL published before Nav2's ParticleCloud (RViz's
# PoseArray display shows it); relative: <ns>/particlecloud.
HYPOTHESES_TOPIC, HYPOTHESES_TYPE = "particlecloud", "geometry_msgs/msg/PoseArray"
HYPOTHESES_PERIOD_S = 0.5  # at most twice a second: a search's places change at the frames' rate
# AMCL's services (relative, as nav2_amcl declares them): a fresh global search, an update without motion.
REINITIALIZE_SERVICE, NOMOTION_SERVICE, EMPTY_SERVICE = (
    "reinitialize_global_localization", "request_nomotion_update", "std_srvs/srv/Empty")
TF_TOPIC, TF_TYPE = "/tf", "tf2_msgs/msg/TFMessage"
# The robot's fixed frames (robot_state_publisher's, latched): the camera's mount on the base, read from
# the chain base -> ... -> the image's frame_id (an optical frame: z forward, x right, y down).
TF_STATIC_TOPIC = "/tf_static"
BASE_FRAMES = ("base_footprint", "base_link")  # REP-120: base_footprint on the floor, base_link on the body
MAP_TOPIC, MAP_TYPE = "/map", "nav_msgs/msg/OccupancyGrid"
CLOCK_TOPIC, CLOCK_TYPE = "/clock", "rosgraph_msgs/msg/Clock"
CMD_VEL_TOPIC, CMD_VEL_TYPE = "cmd_vel", "geometry_msgs/msg/Twist"  # relative: the robot's own
SEARCH_TURN_MAX_RAD_S = 0.5  # the fastest turn a search may command: a camera's frames stay sharp
# Relative: <ns>/initialpose, where a namespaced RViz (nav2_bringup's multi-robot launch) publishes its
# "2D Pose Estimate". The global /initialpose (a single robot's RViz) only where configured: any node on
# the domain may publish on it, and it would restart every robot's filter at once.
INITIAL_POSE_TOPIC = "initialpose"
KEEP = {"odom": 512, "image": 4, "compressed": 4, "camera_info": 1, "initial_pose": 4,  # kept between two polls
        "service": 8}
HINT_STD_MIN = (0.05, 0.05, 0.02)  # m, m, rad: a hint is never taken as exact
HINT_STD_DEFAULT = (0.5, 0.5, 0.26)  # RViz's 2D Pose Estimate spread, for a hint without a covariance


namespace_of = ros2.namespace_of  # the default namespace of a robot (``robot-0`` -> ``/robot_0``)


def relative_sibling(topic: str, name: str) -> str:
    """``camera/image_raw`` -> ``camera/<name>``: image_transport keeps camera_info beside the image."""
    return f"{topic.rsplit('/', 1)[0]}/{name}" if "/" in topic.strip("/") else name


def map_to_odom(map_base, odom_base) -> tuple[float, float, float]:
    """REP-105: the ``map -> odom`` transform that puts the odometry's ``odom -> base_link`` on the fused
    ``map -> base_link``."""
    x, y, yaw = compose_pose(map_base, invert_pose(odom_base))
    return float(x), float(y), float(yaw)


# --- the pose hint -------------------------------------------------------------------------------


def hint_std(covariance) -> tuple[float, float, float]:
    """The spread ``(x, y, yaw)`` of a hint's 3 x 3 covariance: its diagonal, at least :data:`HINT_STD_MIN`;
    RViz's default where it gives none (zeros, or not finite)."""
    variances = np.diag(np.asarray(covariance, np.float64).reshape(3, 3))
    if not np.all(np.isfinite(variances)) or not np.any(variances > 0):
        return HINT_STD_DEFAULT
    return tuple(float(max(math.sqrt(max(v, 0.0)), low)) for v, low in zip(variances, HINT_STD_MIN))


def restart_at(agent, time_s: float, pose, covariance) -> bool:
    """``initialpose``: the agent's filter starts again at ``pose`` with the hint's spread, as AMCL's
    does, and a search in progress ends. The fixes that follow confirm it or, if the hint was wrong,
    are refused until the robot is lost and searches globally (its estimate kept as one place).

    Through :meth:`RobotAgent.restart_at`, so the log gets a ``/vgm/filter`` start that ``vgm play``
    replays. False (counted by the agent) for a covariance that is not one (finite, symmetric,
    positive semi-definite, bounded), a pose beyond the map's coordinates or off its floor.
    """
    if (reason := covariance_refusal("hint covariance", covariance)) is not None:
        agent.refuse(reason)
        return False
    return agent.restart_at(time_s, pose, hint_std(covariance))


# --- the node ------------------------------------------------------------------------------------


def same_camera(a: Camera | None, b: Camera) -> bool:
    return (a is not None and (a.width, a.height) == (b.width, b.height) and np.allclose(a.matrix, b.matrix)
            and np.allclose(a.distortion, b.distortion) and np.isclose(a.pitch_rad, b.pitch_rad)
            and np.isclose(a.yaw_offset_rad, b.yaw_offset_rad))


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vector ``v`` (3,) rotated by the unit quaternion ``q`` (x, y, z, w)."""
    u, w = q[:3], q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation ``a`` after ``b`` (Hamilton product, x y z w)."""
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


MAX_TF_DEPTH = 32  # frames between the base and the camera at most (a loop in the tree ends here)


def camera_mount(transforms: dict, frame: str, bases=BASE_FRAMES) -> tuple[str, float, float, float] | None:
    """The mount of the camera whose optical frame is ``frame``, from static transforms
    (``{child: (parent, translation (3,), rotation (4,) x y z w)}``, each ``parent -> child``):
    ``(base, yaw_rad, pitch_rad, height_m)`` of its viewing direction (+z) and origin in the first
    of ``bases`` the chain from ``frame`` reaches (yaw left positive, pitch up positive, the
    height above that base's origin), or None when the chain reaches none."""
    translation, rotation, at = np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), frame
    chain = {}
    for _ in range(MAX_TF_DEPTH):
        chain[at] = (translation, rotation)
        if at not in transforms:
            break
        parent, t, q = transforms[at]
        translation, rotation, at = t + _rotate(q, translation), _multiply(q, rotation), parent
    chain[at] = (translation, rotation)
    for base in bases:
        if base in chain:
            translation, rotation = chain[base]
            direction = _rotate(rotation, np.array([0.0, 0.0, 1.0]))
            yaw = math.atan2(direction[1], direction[0])
            pitch = math.atan2(direction[2], math.hypot(direction[0], direction[1]))
            return base, yaw, pitch, float(translation[2])
    return None


class Ros2Link:
    """One robot's ROS 2 topics through a node on ``session`` (see the module's docstring).

    Args:
        session: an open Zenoh session connected to the robot's rmw_zenoh router.
        namespace: the robot's ROS 2 namespace (``/robot_7``).
        domain: its ROS_DOMAIN_ID.
        on_bad: ``on_bad(reason)`` for each message dropped (the source counts and logs them).
        node_name: this node's name in the graph.
        image_topic: the raw image topic (relative names are in ``namespace``); ``/compressed`` is
            added for the compressed one, ``camera_info`` is its sibling.
        odom_topic: the robot's odometry (``odom``; ``odometry/filtered`` where robot_localization
            fuses wheels and IMU first).
        tf_topic: ``/tf`` by default; relative (``tf``) in a namespaced Nav2, whose bringup remaps
            ``/tf`` to ``<ns>/tf``.
        initial_pose_topic: ``initialpose`` (relative: ``<ns>/initialpose``) by default; ``/initialpose``
            for a robot alone on its domain whose RViz sends hints there.
        map_frame: the fused pose's frame and the transform's parent.
        odom_frame: the transform's child; default each Odometry's ``header.frame_id``.
        transform_tolerance_s: the transform is stamped this far ahead, as AMCL's is, so that tf
            lookups at the newest sensor time need no extrapolation.
        occupancy, map_topic: the fleet map's occupancy (:class:`fleet.mapdb.Occupancy`) is
            published once on ``map_topic`` (``/map``; ``map`` in a namespaced Nav2) as
            nav_msgs/OccupancyGrid in ``map_frame``, latched as map_server's (transient local,
            depth 1; :mod:`fleet.nav2_map` says which cells are free): Nav2 needs no map_server.
            None for either: no map.
        use_sim_time: stamps are a simulator's (``/clock``, as ``use_sim_time`` in ROS 2): what comes
            in is moved to this machine's clock by the newest ``/clock`` (its time less the moment
            it came), what goes out back to the simulator's; until the first ``/clock``, messages
            are dropped and counted (``no /clock yet``) and ``/map`` waits.
        tf_static_topic: the robot's fixed frames (``/tf_static``): the camera's yaw and pitch on the
            base and its height come from the chain ``base_footprint`` (or ``base_link``) -> ... ->
            the image's ``frame_id``; without one, a level camera looking ahead. None: not read.
        mount_height_m: the map's camera height: a mount from ``/tf_static`` (on ``base_footprint``)
            off by more than 2 cm is reported once (``camera mount``), as a ``camera.toml`` would be refused.
        pose_topic: the fused pose (``amcl_pose``).
        hypotheses_topic: while searching, the hypotheses as geometry_msgs/PoseArray
            (``particlecloud``); None: none.
        autostart: the node brings itself up (configure, activate) and localizes at once; False:
            it waits unconfigured for a lifecycle manager (Nav2's, with this node in its
            ``node_names``) and, as AMCL, takes and publishes nothing unless active.
        search_turn: while the agent searches without a pose, it may turn the robot in place:
            :meth:`command` publishes pure turns on ``<ns>/cmd_vel`` (at most
            :data:`SEARCH_TURN_MAX_RAD_S`) and a stop when the turning ends; it yields for good,
            with a stop, as soon as anything else publishes on ``cmd_vel`` (Nav2, a teleop).

    Raises:
        ValueError: a bad namespace, domain, topic or frame name (:class:`fleet.ros2.Ros2Node` checks the names).
    """

    def __init__(self, session, *, namespace: str, domain: int = ros2.DEFAULT_DOMAIN, on_bad,
                 node_name: str = NODE_NAME, image_topic: str = IMAGE_TOPIC, odom_topic: str = ODOM_TOPIC,
                 tf_topic: str = TF_TOPIC,
                 initial_pose_topic: str = INITIAL_POSE_TOPIC, map_frame: str = "map", odom_frame: str | None = None,
                 transform_tolerance_s: float = 0.1, occupancy=None, map_topic: str | None = MAP_TOPIC,
                 use_sim_time: bool = False, search_turn: bool = False, pose_topic: str = POSE_TOPIC,
                 hypotheses_topic: str | None = HYPOTHESES_TOPIC, autostart: bool = True,
                 tf_static_topic: str | None = TF_STATIC_TOPIC, mount_height_m: float | None = None):
        for what, frame in (("map frame", map_frame), ("odom frame", odom_frame)):
            if frame is not None and not (isinstance(frame, str) and frame and frame.strip() == frame):
                raise ValueError(f"{what} must be a non-empty name without spaces, got {frame!r}")
        if not (math.isfinite(transform_tolerance_s) and 0 <= transform_tolerance_s <= 10):
            raise ValueError(f"transform_tolerance_s must be 0-10 s, got {transform_tolerance_s!r}")
        self.namespace, self.domain, self.on_bad = namespace, domain, on_bad
        self.map_frame, self.odom_frame = map_frame, odom_frame
        self.tolerance_ns = int(round(transform_tolerance_s * 1e9))
        self.camera: Camera | None = None  # from the latest good CameraInfo
        self.camera_since_ns: int | None = None  # the stamp of the first: frames stamped before it have none
        self.odom_pose: tuple[float, float, float] | None = None  # odom -> base_link, the latest Odometry's
        self.odom_frame_seen = "odom"
        self.published = collections.Counter()
        self._bad_seen = 0
        self._queues = {what: collections.deque(maxlen=n) for what, n in KEEP.items()}
        self.use_sim_time = bool(use_sim_time)
        self.sim_offset_ns: int | None = None  # the simulator's time less this machine's, by the newest /clock
        self._clock = collections.deque(maxlen=1)  # (this machine's ns when it came, the /clock message)
        topics = {"odom": odom_topic, "image": image_topic, "compressed": f"{image_topic}/compressed",
                  "camera_info": relative_sibling(image_topic, "camera_info"), "initial_pose": initial_pose_topic}
        self.static_transforms: dict = {}  # child -> (parent, translation, rotation): /tf_static's
        self._static = collections.deque(maxlen=64)  # TFMessages that came, for the runner's thread
        self.mount_height_m, self.mount = mount_height_m, None  # the map's camera height; the mount found
        self.tf_broadcast = True
        self.max_turn_rad_s = SEARCH_TURN_MAX_RAD_S
        self._hypotheses_sent_ns = 0
        self.node = ros2.Ros2Node(session, node_name, namespace=namespace, domain=domain)
        try:
            for what, topic in topics.items():
                # Zenoh's threads only queue (deque appends are atomic); the runner's thread reads them.
                self.node.subscribe(topic, TOPICS_IN[what],
                                    lambda message, attachment, queue=self._queues[what]: queue.append(message))
            if tf_static_topic is not None:  # latched: robot_state_publisher sent it long ago
                self.node.subscribe(tf_static_topic, TF_TYPE, lambda message, attachment: self._static.append(message),
                                    depth=100, transient_local=True)
            # Latched, as nav2_amcl's (keep last 1, transient local): RViz or a commander that joins
            # later gets the last pose at once.
            self.pose_out = self.node.publisher(pose_topic, POSE_TYPE, depth=1, transient_local=True)
            self.hypotheses_out = (None if hypotheses_topic is None else
                                   self.node.publisher(hypotheses_topic, HYPOTHESES_TYPE, depth=1))
            self.tf_out = self.node.publisher(tf_topic, TF_TYPE)
            self.search_turn, self.turning, self.yielded = bool(search_turn), False, False
            self._others_on_cmd_vel = 0  # cmd_vel samples not ours: counted on Zenoh's thread
            if self.search_turn:
                self.cmd_vel_out = self.node.publisher(CMD_VEL_TOPIC, CMD_VEL_TYPE)
                self.node.subscribe(CMD_VEL_TOPIC, CMD_VEL_TYPE, self._on_cmd_vel)
            if self.use_sim_time:
                self.node.subscribe(CLOCK_TOPIC, CLOCK_TYPE,
                                    lambda message, attachment: self._clock.append((time.time_ns(), message)))
            self.map_out, self._map_pending = None, None
            if occupancy is not None and map_topic is not None:
                self.map_out = self.node.publisher(map_topic, MAP_TYPE, depth=1, transient_local=True)
                self._map_pending = occupancy
            for service, kind in ((REINITIALIZE_SERVICE, "reinitialize"), (NOMOTION_SERVICE, "request_fix")):
                self.node.service(service, EMPTY_SERVICE, lambda request, kind=kind: self._asked(kind))
            self.parameters = ros2.Parameters(self.node, self._parameters(map_frame, odom_frame, transform_tolerance_s))
            self.lifecycle = ros2.Lifecycle(self.node, on_transition=self._on_transition)
            if autostart:
                self.lifecycle.trigger(ros2.lifecycle.CONFIGURE)
                self.lifecycle.trigger(ros2.lifecycle.ACTIVATE)
        except Exception:
            self.node.close()
            raise
        self.topics = topics

    # --- a Nav2 localizer's node: lifecycle, parameters, AMCL's services ---------------------------

    @property
    def active(self) -> bool:
        """Takes messages and publishes (the lifecycle's active state)."""
        return self.lifecycle.active

    def _on_transition(self, transition: int, goal: int) -> bool:
        """AMCL's transitions: activating publishes the map (if not yet: it is latched) and lets
        messages in; deactivating, cleaning up and shutting down stop a turn first."""
        if goal == ros2.lifecycle.ACTIVE and self._map_pending is not None and not self.use_sim_time:
            self._publish_map(time.time_ns())
        if goal != ros2.lifecycle.ACTIVE and self.search_turn and self.turning:
            self.cmd_vel_out.publish(ros2.twist())
            self.published["cmd_vel"] += 1
            self.turning = False
        log.info("%s: %s", self.namespace, ros2.lifecycle.STATE_LABELS[goal])
        return True

    def _asked(self, kind: str):
        """A service call for the agent (reinitialize, request_fix): queued for the runner's thread."""
        self._queues["service"].append((kind, time.time_ns()))
        return ros2.new_message(f"{EMPTY_SERVICE}_Response")

    def _parameters(self, map_frame: str, odom_frame: str | None, tolerance_s: float) -> list:
        """The agent's ROS 2 parameters, by AMCL's names where AMCL has the same setting."""
        Parameter = ros2.lifecycle.Parameter

        def tolerance(value: float) -> None:
            self.tolerance_ns = int(round(value * 1e9))

        def broadcast(value: bool) -> None:
            self.tf_broadcast = value

        def turn_speed(value: float) -> None:
            self.max_turn_rad_s = value

        return [
            Parameter("use_sim_time", self.use_sim_time, "stamps follow /clock (set at start: --use-sim-time)",
                      read_only=True),
            Parameter("global_frame_id", map_frame, "the fused pose's frame, the transform's parent", read_only=True),
            Parameter("odom_frame_id", odom_frame or "", "the transform's child ('': each Odometry's frame)",
                      read_only=True),
            Parameter("transform_tolerance", tolerance_s, "s the map -> odom transform is stamped ahead",
                      low=0.0, high=10.0, apply=tolerance),
            Parameter("tf_broadcast", True, "publish map -> odom on tf", apply=broadcast),
            Parameter("search_turn", self.search_turn, "the search may turn the robot on cmd_vel (set at start)",
                      read_only=True),
            Parameter("max_search_turn_speed", SEARCH_TURN_MAX_RAD_S, "rad/s: the search's turns at most",
                      low=0.05, high=SEARCH_TURN_MAX_RAD_S, apply=turn_speed),
        ]

    def _on_cmd_vel(self, message, attachment) -> None:
        if attachment is None or attachment.source_gid != self.cmd_vel_out.gid:
            self._others_on_cmd_vel += 1

    def command(self, twist) -> None:
        """The agent's body velocity ``twist`` (vx, vy, omega): with ``search_turn``, a pure turn goes
        out on ``cmd_vel`` (bounded), and one stop when turning ends; anything else (driving is
        Nav2's) is not sent. Once another node has published on ``cmd_vel``: a stop, then nothing."""
        if not self.search_turn or self.yielded or not self.active:
            return
        if self._others_on_cmd_vel:
            self.yielded = True
            self.cmd_vel_out.publish(ros2.twist())
            self.published["cmd_vel"] += 1
            log.info("%s: another node drives the robot (cmd_vel): the search turns it no more", self.namespace)
            return
        vx, vy, omega = (float(v) for v in twist)
        if abs(vx) < 1e-9 and abs(vy) < 1e-9 and abs(omega) > 1e-9 and math.isfinite(omega):
            limit = self.max_turn_rad_s
            self.cmd_vel_out.publish(ros2.twist(omega=max(-limit, min(limit, omega))))
            self.turning = True
        elif self.turning:
            self.cmd_vel_out.publish(ros2.twist())
            self.turning = False
        else:
            return
        self.published["cmd_vel"] += 1

    def _publish_map(self, time_ns: int) -> None:
        occupancy, self._map_pending = self._map_pending, None
        self.map_out.publish(ros2.occupancy_grid(
            self._stamp_out(time_ns), frame_id=self.map_frame, grid=occupancy2grid(occupancy),
            resolution_m=occupancy.resolution_m, origin_xy=occupancy.origin_xy))
        self.published["map"] += 1

    def _stamp_in(self, time_ns: int) -> int:
        """A message's stamp on this machine's clock."""
        return time_ns - self.sim_offset_ns if self.use_sim_time else time_ns

    def _stamp_out(self, time_ns: int) -> int:
        """A moment on this machine's clock as the stamp of what goes out."""
        return time_ns + self.sim_offset_ns if self.use_sim_time else time_ns

    def _follow_clock(self) -> bool:
        """With sim time: the offset from the newest ``/clock``; False while there has been none
        (what came meanwhile is dropped and counted)."""
        if not self.use_sim_time:
            return True
        if self._clock:
            arrived_ns, message = self._clock.pop()
            simulated = self._read(lambda m: ros2.time_ns_of(m.clock), message, "clock")
            if simulated is not None:
                self.sim_offset_ns = simulated - arrived_ns
        if self.sim_offset_ns is None:
            for what in ("image", "compressed", "camera_info", "odom", "initial_pose"):
                for _ in self._take(what):
                    self.on_bad("no /clock yet")
            return False
        if self._map_pending is not None and self.active:
            self._publish_map(time.time_ns())
        return True

    def _take(self, what: str) -> list:
        queue, got = self._queues[what], []
        while queue:
            got.append(queue.popleft())
        return got

    def drain(self) -> list[tuple[str, int, object]]:
        """What came since the last call, as ``(kind, time_ns, value)``: ``odom`` (the (3,) body twist),
        ``frame`` (an image array, BGR or gray), ``initial_pose`` (``(pose, covariance 3 x 3)``, stamped
        when it came: a hint applies now), oldest first. The camera (:attr:`camera`) is updated first."""
        if not self._follow_clock():
            return []
        if not self.active:  # as AMCL's: an inactive node takes nothing (nothing is bad about it)
            for what in self._queues:
                self._take(what)
            return []
        # Images first, then CameraInfo: one sent just before its image is then always read with it.
        images = [*self._take("image"), *self._take("compressed")]
        while self._static:
            for parent, child, translation, rotation in self._read(ros2.rigid_transforms_of, self._static.popleft(),
                                                                   "tf_static") or []:
                self.static_transforms[child] = (parent, translation, rotation)
        for message in self._take("camera_info"):
            camera = self._read(ros2.camera_of, message, "camera_info")  # checked as a real camera's
            if camera is None:
                continue
            stamp = self._stamp_in(ros2.time_ns_of(message.header.stamp))
            self.camera_since_ns = stamp if self.camera_since_ns is None else min(self.camera_since_ns, stamp)
            camera = Camera(*camera, **self._mounted(message.header.frame_id))
            if not same_camera(self.camera, camera):
                self.camera = camera
        events = []
        for message in self._take("odom"):
            odometry = self._read(_checked_odometry, message, "odometry")
            if odometry is not None:
                time_ns, pose, twist = odometry
                self.odom_pose, self.odom_frame_seen = pose, message.header.frame_id or "odom"
                events.append(("odom", self._stamp_in(time_ns), np.array(twist, np.float64)))
        for message in images:
            frame = self._read(lambda m: (self._stamp_in(ros2.time_ns_of(m.header.stamp)), ros2.image_of(m)),
                               message, "image")
            if frame is not None:
                events.append(("frame", *frame))
        for message in self._take("initial_pose"):
            hint = self._read(ros2.pose_of, message, "initial pose")
            if hint is not None and message.header.frame_id not in (self.map_frame, ""):
                self.on_bad(f"initial pose in frame {message.header.frame_id!r}, not {self.map_frame!r}")
            elif hint is not None:  # a stamp of 0 is "now" in ROS 2 (ros2 topic pub sends it)
                events.append(("initial_pose", self._stamp_in(hint[0]) if hint[0] else time.time_ns(), hint[1:]))
        for kind, asked_ns in self._take("service"):
            events.append((kind, asked_ns, None))
        for _ in range(self.node.bad_samples - self._bad_seen):  # samples that were not their topic's message
            self.on_bad(f"malformed ros2 sample: {self.node.last_bad_reason}")
        self._bad_seen = self.node.bad_samples
        events.sort(key=lambda event: event[1])
        return events

    def _mounted(self, frame: str) -> dict:
        """The camera's pitch and yaw on the base from ``/tf_static`` (none yet: level, ahead); a
        height off the map's is reported once, when the mount is first found or changes."""
        mount = camera_mount(self.static_transforms, frame)
        if mount is None:
            return {}
        base, yaw, pitch, height = mount
        if mount != self.mount:
            self.mount = mount
            log.info("%s: camera %s on %s: yaw %.1f deg, pitch %.1f deg, %.3f m up (/tf_static)", self.namespace,
                     frame, base, math.degrees(yaw), math.degrees(pitch), height)
            if (base == "base_footprint" and self.mount_height_m is not None
                    and abs(height - self.mount_height_m) > MOUNT_HEIGHT_TOLERANCE_M):
                self.on_bad(f"camera mount: {frame} is {height:.3f} m above base_footprint by /tf_static, the map's "
                            f"camera {self.mount_height_m:.3f} m: its edges miss the templates' (build the map "
                            "at the robot's camera height)")
        return {"pitch_rad": pitch, "yaw_offset_rad": yaw}

    def _read(self, reader, message, what: str):
        """``reader(message)``, or None (reported) when the message holds no usable value."""
        try:
            return reader(message)
        except ValueError as error:
            self.on_bad(f"bad {what}: {error}")
        except Exception as error:  # noqa: BLE001 (a bug on one message must not end every robot's loop)
            self.on_bad(what, error)
        return None

    def publish_pose(self, time_ns: int, pose, covariance) -> None:
        """The fused ``map -> base_link`` at ``time_ns``: ``amcl_pose``, and ``map -> odom`` on ``/tf`` once an
        Odometry has given ``odom -> base_link``."""
        if self.use_sim_time and self.sim_offset_ns is None or not self.active:
            return  # no simulator time to stamp it with yet, or not active
        pose = tuple(float(v) for v in pose)
        time_ns = self._stamp_out(time_ns)
        self.pose_out.publish(ros2.pose_with_covariance(time_ns, frame_id=self.map_frame, x=pose[0], y=pose[1],
                                                        yaw=pose[2], covariance_xy_yaw=np.asarray(covariance)))
        self.published["pose"] += 1
        if self.odom_pose is None or not self.tf_broadcast:
            return  # no odom frame yet (REP-105's map -> odom needs the odometry's pose), or not wanted
        x, y, yaw = map_to_odom(pose, self.odom_pose)
        self.tf_out.publish(ros2.transform(time_ns + self.tolerance_ns, parent=self.map_frame,
                                           child=self.odom_frame or self.odom_frame_seen, x=x, y=y, yaw=yaw))
        self.published["tf"] += 1

    def publish_hypotheses(self, time_ns: int, poses) -> None:
        """While searching: the hypotheses' (3,) poses as a PoseArray in the map frame, at most every
        :data:`HYPOTHESES_PERIOD_S`."""
        if (self.hypotheses_out is None or not self.active or self.use_sim_time and self.sim_offset_ns is None
                or time_ns - self._hypotheses_sent_ns < HYPOTHESES_PERIOD_S * 1e9):
            return
        self._hypotheses_sent_ns = time_ns
        self.hypotheses_out.publish(ros2.pose_array(self._stamp_out(time_ns), frame_id=self.map_frame, poses=poses))
        self.published["hypotheses"] += 1

    def close(self) -> None:
        self.node.close()


def _checked_odometry(message):
    """:func:`fleet.ros2.odometry_of`, refused (ValueError) where its pose or twist is beyond the wire's
    bounds: its pose is ``odom -> base_link`` of the ``map -> odom`` transform (1e308 made it inf)."""
    time_ns, pose, twist = ros2.odometry_of(message)
    if (reason := pose_refusal("odometry pose", pose) or twist_refusal(twist)) is not None:
        raise ValueError(reason)
    return time_ns, pose, twist
