"""fleet.ros2: rmw_zenoh's keys, attachments and liveliness tokens, CDR, the messages, and a node on Zenoh."""

from __future__ import annotations

import math
import struct
import threading
import time

import numpy as np
import pytest

from fleet import ros2

# RIHS01 hashes of ROS 2 Jazzy, found outside this project: std_msgs/msg/String in rmw_zenoh's
# docs/design.md (its key expression examples); nav_msgs/msg/Odometry and tf2_msgs/msg/TFMessage in
# `ros2 topic info -v` output captured on a Jazzy system (ROS_DISTRO=jazzy), nav_msgs/msg/OccupancyGrid
# in such output of RViz's /map subscription; the rest in several independent Jazzy type tables
# (golden-hash tests of CDR libraries, generated bindings), OccupancyGrid, Clock and Twist in these too.
JAZZY_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "sensor_msgs/msg/Image": "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
    "sensor_msgs/msg/CompressedImage": "RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a",
    "sensor_msgs/msg/CameraInfo": "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "nav_msgs/msg/OccupancyGrid": "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/PoseArray": "RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0",
    "lifecycle_msgs/msg/TransitionEvent": "RIHS01_d5f8873a2f0146498f812d7885c7327ce27e463d36811d8792f35ee38c0d6c38",
}

# Jazzy's service hashes, as hiroz 0.2.1 (ZettaScale's Rust ROS 2, its own REP-2011 code) generates
# them; ``ros2 service info -v`` prints the same for std_srvs/Empty (turtlesim's reset).
JAZZY_SERVICE_HASHES = {
    "lifecycle_msgs/srv/GetState": "RIHS01_800a0a5aae599782b02932de0caf563f6dc4e7e94b794eadde075ba2cbef9795",
    "lifecycle_msgs/srv/ChangeState": "RIHS01_356fe34f0475a43acf54542013af4167b0e729f77ea22ffb045c6ad8e20668e5",
    "lifecycle_msgs/srv/GetAvailableStates": "RIHS01_00a07d79d2207d71e81a8cbc1880e5d924cc16d4688ea8e8e06e443dc8f8aa1d",
    "lifecycle_msgs/srv/GetAvailableTransitions":
        "RIHS01_59b7ecefce0982a8a844b9f2c4f14764c1c4543cc55e72924e2aa4adad83e9bc",
    "rcl_interfaces/srv/ListParameters": "RIHS01_3e6062bfbb27bfb8730d4cef2558221f51a11646d78e7bb30a1e83afac3aad9d",
    "rcl_interfaces/srv/GetParameters": "RIHS01_bf9803d5c74cf989a5de3e0c2e99444599a627c7ff75f97b8c05b01003675cbc",
    "rcl_interfaces/srv/SetParameters": "RIHS01_56eed9a67e169f9cb6c1f987bc88f868c14a8fc9f743a263bc734c154015d7e0",
    "rcl_interfaces/srv/SetParametersAtomically":
        "RIHS01_0e192ef259c07fc3c07a13191d27002222e65e00ccec653ca05e856f79285fcd",
    "rcl_interfaces/srv/DescribeParameters": "RIHS01_845b484d71eb0673dae682f2e3ba3c4851a65a3dcfb97bddd82c5b57e91e4cff",
    "rcl_interfaces/srv/GetParameterTypes": "RIHS01_da199c878688b3e530bdfe3ca8f74cb9fa0c303101e980a9e8f260e25e1c80ca",
    "std_srvs/srv/Empty": "RIHS01_5888399dedec5ccc85ea6451949fd2c9f97bfdf963f9a588821639fcd31b5d19",
}

# rmw_zenoh docs/design.md, "Graph Cache", "Examples using the demo_nodes_cpp package", literally.
DESIGN_NODE = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
DESIGN_SUBSCRIPTION = ("@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
                       "std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f"
                       "6b1a18/::,10:,:,:,,")
DESIGN_PUBLISHER = ("@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
                    "std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a1"
                    "8/::,7:,:,:,,")
DESIGN_SERVICE = ("@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
                  "example_interfaces::srv::dds_::AddTwoInts_/RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf"
                  "30364858239c81a/::,10:,:,:,,")


def test_the_type_hashes_are_jazzys():
    for name, expected in JAZZY_HASHES.items():
        assert ros2.type_hash(name) == expected, name
    assert set(ros2.MESSAGE_TYPES) == set(ros2.USED_TYPES)
    assert all(ros2.MESSAGE_TYPES[name] == JAZZY_HASHES[name] for name in ros2.USED_TYPES)
    with pytest.raises(ValueError, match="unknown ROS 2 message or service type"):
        ros2.type_hash("vgm_msgs/msg/Nothing")


def test_the_service_hashes_are_jazzys():
    assert ros2.SERVICE_TYPES == JAZZY_SERVICE_HASHES
    # One that rmw_zenoh's design doc prints, made the same way from its .srv text: REP-2011's four
    # types (Request, Response, Event with service_msgs/ServiceEventInfo, the service).
    from fleet._ros2_messages import _service_types, typestore

    store = typestore()
    store.register(_service_types("example_interfaces/srv/AddTwoInts", "int64 a\nint64 b", "int64 sum"))
    assert store.hash_rihs01("example_interfaces/srv/AddTwoInts") == DESIGN_SERVICE.split("/")[11]


def test_topic_keys_follow_the_design_docs_examples():
    # design.md, "Topic and Service name mapping to Zenoh key expressions".
    hash_ = JAZZY_HASHES["std_msgs/msg/String"]
    assert ros2.topic_key("/chatter", "std_msgs/msg/String") == f"0/chatter/std_msgs::msg::dds_::String_/{hash_}"
    assert ros2.topic_key("/robot1/chatter", "std_msgs/msg/String") == \
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{hash_}"
    assert ros2.topic_key("/robot_7/odom", "nav_msgs/msg/Odometry", domain=3) == \
        f"3/robot_7/odom/nav_msgs::msg::dds_::Odometry_/{JAZZY_HASHES['nav_msgs/msg/Odometry']}"
    for bad in ("odom", "/", "/odom/", "/a//b"):
        with pytest.raises(ValueError):
            ros2.topic_key(bad, "nav_msgs/msg/Odometry")
    with pytest.raises(ValueError, match="domain"):
        ros2.topic_key("/odom", "nav_msgs/msg/Odometry", domain=-1)


def test_names_are_qualified_in_the_namespace():
    assert ros2.qualify("/robot_7", "odom") == "/robot_7/odom"
    assert ros2.qualify("/robot_7", "camera/image_raw") == "/robot_7/camera/image_raw"
    assert ros2.qualify("/", "odom") == "/odom"
    assert ros2.qualify("/robot_7", "/tf") == "/tf"
    for namespace, name in (("/robot_7", "~/odom"), ("/robot_7", "1odom"), ("/robot_7", "od__om"),
                            ("/robot_7", "odom/"), ("robot_7", "odom"), ("/robot_7/", "odom"), ("/robot_7", ""),
                            ("/robot_7", "{node}/odom"), ("/robot 7", "odom")):
        with pytest.raises(ValueError):
            ros2.qualify(namespace, name)


def test_a_gid_is_rmw_zenohs_xxh3_128_of_the_token_low_half_first():
    """rmw_zenoh's Entity: XXH3-128 of the liveliness key expression, memcpy of low64 then high64
    (little-endian machines). XXH3-128 itself against xxHash's published value for empty input."""
    import xxhash

    assert xxhash.xxh3_128(b"").hexdigest() == "99aa06d3014798d86001c324468d497f"  # high64 then low64
    token = "@ros2_lv/0/aac3178e146ba6f1fc6e6a4085e77f21/0/11/MP/%/%/robot_7/%amcl_pose/" \
            "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_" + "0" * 64 + "/::,1:,:,:,,"
    value = xxhash.xxh3_128(token.encode()).hexdigest()
    low64, high64 = int(value[16:], 16), int(value[:16], 16)
    assert ros2.gid_of(token) == struct.pack("<QQ", low64, high64)
    assert ros2.gid_of(token) != ros2.gid_of(token.replace("robot_7", "robot_8"))
    assert ros2.gid_of("") == struct.pack("<QQ", 0x6001C324468D497F, 0x99AA06D3014798D8)


def test_an_attachment_is_33_bytes_as_design_md_lays_it_out():
    gid = bytes(range(16))
    attachment = ros2.Attachment(sequence_number=7, source_timestamp_ns=1_700_000_000_123_456_789, source_gid=gid)
    data = ros2.encode_attachment(attachment)
    # "8 bytes for the sequence number (int64_t), encoded as a little-endian; 8 bytes for the timestamp
    # ...; 1 byte for the length of the publisher GID (currently always 16); 16 bytes for the GID".
    assert data == struct.pack("<qq", 7, 1_700_000_000_123_456_789) + b"\x10" + gid
    assert ros2.decode_attachment(data) == attachment
    for bad in (b"", data[:-1], data + b"\x00", data[:16] + b"\x08" + gid):
        with pytest.raises(ValueError):
            ros2.decode_attachment(bad)
    with pytest.raises(ValueError, match="16 bytes"):
        ros2.encode_attachment(ros2.Attachment(1, 1, b"short"))
    with pytest.raises(ValueError, match="int64"):
        ros2.encode_attachment(ros2.Attachment(2**63, 1, gid))


def test_tokens_reproduce_the_design_docs_examples():
    assert ros2.node_token(domain=2, zid="aac3178e146ba6f1fc6e6a4085e77f21", node_id=0, namespace="/",
                           name="listener") == DESIGN_NODE
    assert ros2.endpoint_token(kind="MS", domain=2, zid="aac3178e146ba6f1fc6e6a4085e77f21", node_id=0, entity_id=10,
                               namespace="/", node_name="listener", topic="/chatter",
                               type_name="std_msgs/msg/String") == DESIGN_SUBSCRIPTION
    assert ros2.endpoint_token(kind="MP", domain=2, zid="8b20917502ee955ac4476e0266340d5c", node_id=0, entity_id=10,
                               namespace="/", node_name="talker", topic="/chatter", type_name="std_msgs/msg/String",
                               qos=ros2.qos_key(depth=7)) == DESIGN_PUBLISHER


def test_the_design_docs_tokens_parse():
    node = ros2.parse_token(DESIGN_NODE)
    assert node == {"kind": "NN", "domain": 2, "zid": "aac3178e146ba6f1fc6e6a4085e77f21", "node_id": 0,
                    "entity_id": 0, "enclave": "/", "namespace": "/", "node_name": "listener"}
    publisher = ros2.parse_token(DESIGN_PUBLISHER)
    assert (publisher["kind"], publisher["entity_id"], publisher["node_name"], publisher["topic"]) == \
        ("MP", 10, "talker", "/chatter")
    assert publisher["type_name"] == "std_msgs/msg/String"
    assert publisher["type_hash"] == JAZZY_HASHES["std_msgs/msg/String"]
    assert publisher["qos_profile"] == {"reliability": "reliable", "durability": "volatile",
                                        "history": "keep_last", "depth": 7}
    service = ros2.parse_token(DESIGN_SERVICE)
    assert (service["kind"], service["topic"], service["type_name"]) == \
        ("SS", "/add_two_ints", "example_interfaces/srv/AddTwoInts")


def test_our_tokens_parse_back():
    zid = "35014fbe89d585c32f08f47d73e62323"
    node = ros2.node_token(domain=45, zid=zid, node_id=3, namespace="/fleet/robot_7", name="vgm_agent",
                           enclave="/secure/robot_7")
    assert node == f"@ros2_lv/45/{zid}/3/3/NN/%secure%robot_7/%fleet%robot_7/vgm_agent"
    assert ros2.parse_token(node)["enclave"] == "/secure/robot_7"
    qos = ros2.qos_key(depth=1, transient_local=True)
    assert qos == ":1:,1:,:,:,,"  # what a live static_transform_publisher's /tf_static token carries
    token = ros2.endpoint_token(kind="MP", domain=45, zid=zid, node_id=3, entity_id=4, namespace="/fleet/robot_7",
                                node_name="vgm_agent", topic="/fleet/robot_7/pose", qos=qos,
                                type_name="geometry_msgs/msg/PoseWithCovarianceStamped")
    fields = ros2.parse_token(token)
    assert {k: fields[k] for k in ("kind", "domain", "zid", "node_id", "entity_id", "namespace", "node_name", "topic",
                                   "type_name", "type_hash", "qos")} == {
        "kind": "MP", "domain": 45, "zid": zid, "node_id": 3, "entity_id": 4, "namespace": "/fleet/robot_7",
        "node_name": "vgm_agent", "topic": "/fleet/robot_7/pose",
        "type_name": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "type_hash": JAZZY_HASHES["geometry_msgs/msg/PoseWithCovarianceStamped"], "qos": qos}
    assert fields["qos_profile"]["durability"] == "transient_local"
    assert ros2.parse_token(ros2.endpoint_token(kind="MS", domain=0, zid="1f", node_id=0, entity_id=1, namespace="/",
                                                node_name="n", topic="/x", type_name="std_msgs/msg/String",
                                                qos=ros2.qos_key(best_effort=True, keep_all=True, depth=42))
                            )["qos_profile"] == {"reliability": "best_effort", "durability": "volatile",
                                                 "history": "keep_all", "depth": 42}


def test_malformed_tokens_are_refused():
    for bad in ("", "@ros2_lv/0", DESIGN_NODE.replace("@ros2_lv", "@ros2"), DESIGN_NODE.replace("/NN/", "/XX/"),
                DESIGN_NODE + "/extra", DESIGN_SUBSCRIPTION.rsplit("/", 1)[0],
                DESIGN_SUBSCRIPTION.replace("::,10:,:,:,,", "1:2"),
                DESIGN_SUBSCRIPTION.replace("::,10:,:,:,,", "7::,10:,:,:,,"),
                DESIGN_SUBSCRIPTION.replace("RIHS01_df66", "RIHS02_df66"),
                DESIGN_SUBSCRIPTION.replace("std_msgs::msg::dds_::String_", "std_msgs/String"),
                DESIGN_NODE.replace("/0/0/", "/x/0/"), DESIGN_NODE.replace("/%/%/", "//%/")):
        with pytest.raises(ValueError):
            ros2.parse_token(bad)
    with pytest.raises(ValueError, match="'MP'"):
        ros2.endpoint_token(kind="NN", domain=0, zid="1f", node_id=0, entity_id=1, namespace="/", node_name="n",
                            topic="/x", type_name="std_msgs/msg/String")
    with pytest.raises(ValueError, match="Zenoh id"):
        ros2.node_token(domain=0, zid="XYZ", node_id=0, namespace="/", name="n")


# --- CDR and the messages -----------------------------------------------------------------------------

T = 1_700_000_123_456_789_012


def roundtrip(message, type_name):
    data = ros2.serialize(message, type_name)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
    return ros2.deserialize(data, type_name)


def test_odometry_round_trips_and_its_twist_is_the_bodys():
    message = ros2.odometry(T, x=1.5, y=-2.0, yaw=3.0, vx=0.4, vy=-0.1, omega=0.25)
    assert (message.header.frame_id, message.child_frame_id) == ("odom", "base_link")
    time_ns, pose, twist = ros2.odometry_of(roundtrip(message, "nav_msgs/msg/Odometry"))
    assert time_ns == T
    np.testing.assert_allclose(pose, (1.5, -2.0, 3.0), atol=1e-12)
    assert twist == (0.4, -0.1, 0.25)
    with pytest.raises(ValueError, match="finite"):
        ros2.odometry(T, x=math.nan, y=0, yaw=0, vx=0, vy=0, omega=0)
    with pytest.raises(ValueError, match="0 .."):
        ros2.stamp(-1)


def test_images_decode_to_gray_or_bgr():
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert np.array_equal(ros2.image_of(roundtrip(ros2.image_mono8(T, "camera", gray), "sensor_msgs/msg/Image")), gray)
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    store = ros2.image_mono8(T, "camera", gray)  # a template for hand-made colour images
    for encoding, expected in (("rgb8", rgb[:, :, ::-1]), ("bgr8", rgb)):
        padded = np.hstack([rgb.reshape(2, 9), np.zeros((2, 3), np.uint8)])  # rows padded to 12 bytes
        image = type(store)(header=store.header, height=2, width=3, encoding=encoding, is_bigendian=0, step=12,
                            data=padded.ravel())
        assert np.array_equal(ros2.image_of(roundtrip(image, "sensor_msgs/msg/Image")), expected)
    odd = type(store)(header=store.header, height=3, width=4, encoding="mono16", is_bigendian=0, step=8,
                      data=np.zeros(24, np.uint8))
    with pytest.raises(ValueError, match="mono16"):
        ros2.image_of(odd)
    short = type(store)(header=store.header, height=3, width=4, encoding="mono8", is_bigendian=0, step=4,
                        data=np.zeros(11, np.uint8))
    with pytest.raises(ValueError, match="cannot hold"):
        ros2.image_of(short)


def test_a_jpeg_round_trips():
    import cv2

    gray = (np.arange(64 * 48) % 251).astype(np.uint8).reshape(48, 64)
    ok, jpeg = cv2.imencode(".jpg", gray)
    assert ok
    message = roundtrip(ros2.compressed_image(T, "camera", jpeg.tobytes()), "sensor_msgs/msg/CompressedImage")
    assert message.format == "jpeg"
    decoded = ros2.image_of(message)
    assert decoded.shape == (48, 64) and np.abs(decoded.astype(int) - gray).mean() < 8
    with pytest.raises(ValueError, match="JPEG"):
        ros2.compressed_image(T, "camera", b"not a jpeg")
    broken = type(message)(header=message.header, format="jpeg", data=np.frombuffer(b"\xff\xd8junk", np.uint8))
    with pytest.raises(ValueError, match="does not decode"):
        ros2.image_of(broken)


def test_camera_info_round_trips():
    matrix = np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]])
    distortion = np.array([-0.1, 0.01, 0.001, -0.002, 0.0])
    message = roundtrip(ros2.camera_info(T, "camera", 320, 240, matrix, distortion), "sensor_msgs/msg/CameraInfo")
    assert message.distortion_model == "plumb_bob"
    width, height, k, d = ros2.camera_of(message)
    assert (width, height) == (320, 240)
    assert np.array_equal(k, matrix) and np.array_equal(d, distortion)
    assert np.array_equal(np.asarray(message.p).reshape(3, 4)[:, :3], matrix)
    with pytest.raises(ValueError, match="not calibrated"):
        ros2.camera_of(ros2.camera_info(T, "camera", 320, 240, np.zeros((3, 3)), distortion))
    with pytest.raises(ValueError):
        ros2.camera_info(T, "camera", 320, 240, matrix, distortion[:4])


def test_a_pose_with_covariance_fills_x_y_and_yaw_of_the_6_by_6():
    covariance = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.003], [0.002, -0.003, 0.01]])
    message = ros2.pose_with_covariance(T, x=4.0, y=5.0, yaw=-1.0, covariance_xy_yaw=covariance)
    full = np.asarray(message.pose.covariance).reshape(6, 6)
    assert full[0, 0] == 0.04 and full[1, 5] == -0.003 and full[5, 5] == 0.01 and full[0, 5] == 0.002
    assert not full[2:5].any() and not full[:, 2:5].any()  # z, roll, pitch stay 0, as AMCL's do
    time_ns, pose, back = ros2.pose_of(roundtrip(message, "geometry_msgs/msg/PoseWithCovarianceStamped"))
    assert time_ns == T and message.header.frame_id == "map"
    np.testing.assert_allclose(pose, (4.0, 5.0, -1.0), atol=1e-12)
    assert np.array_equal(back, covariance)


def test_an_occupancy_grid_round_trips_row_0_at_the_origin():
    grid = np.full((3, 4), 0, np.int8)
    grid[0, 3], grid[2, 0] = 100, -1
    message = roundtrip(ros2.occupancy_grid(T, grid=grid, resolution_m=0.05, origin_xy=(-1.25, 3.5)),
                        "nav_msgs/msg/OccupancyGrid")
    assert (message.info.width, message.info.height) == (4, 3)
    assert list(message.data[:4]) == [0, 0, 0, 100]  # data row by row from the origin
    time_ns, frame, back, resolution, origin = ros2.occupancy_grid_of(message)
    assert (time_ns, frame, origin) == (T, "map", (-1.25, 3.5))
    assert abs(resolution - 0.05) < 1e-7  # float32 on the wire
    np.testing.assert_array_equal(back, grid)
    for bad in (np.zeros((0, 3), np.int8), np.full((2, 2), 101), np.zeros(4, np.int8)):
        with pytest.raises(ValueError):
            ros2.occupancy_grid(T, grid=bad, resolution_m=0.05, origin_xy=(0.0, 0.0))
    short = ros2.occupancy_grid(T, grid=grid, resolution_m=0.05, origin_xy=(0.0, 0.0))
    short.data = short.data[:-1]
    with pytest.raises(ValueError, match="width x height"):
        ros2.occupancy_grid_of(short)
    huge = ros2.occupancy_grid(T, grid=grid, resolution_m=0.05, origin_xy=(0.0, 0.0))
    huge.info.width = huge.info.height = 1 << 20
    with pytest.raises(ValueError, match="info"):
        ros2.occupancy_grid_of(huge)


def test_a_transform_round_trips_and_yaw_comes_from_any_quaternion():
    message = roundtrip(ros2.transform(T, x=1.0, y=2.0, yaw=0.5), "tf2_msgs/msg/TFMessage")
    ((parent, child, x, y, yaw),) = ros2.transform_of(message)
    assert (parent, child, x, y) == ("map", "odom", 1.0, 2.0) and yaw == pytest.approx(0.5)
    q = message.transforms[0].transform.rotation
    scaled = type(q)(x=q.x * 3, y=q.y * 3, z=q.z * 3, w=q.w * 3)
    assert ros2.yaw_of_quaternion(scaled) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="zero quaternion"):
        ros2.yaw_of_quaternion(type(q)(x=0.0, y=0.0, z=0.0, w=0.0))
    with pytest.raises(ValueError, match="finite"):
        ros2.yaw_of_quaternion(type(q)(x=0.0, y=0.0, z=math.inf, w=1.0))


def test_malformed_cdr_is_a_value_error():
    good = ros2.serialize(ros2.odometry(T, x=1, y=2, yaw=0, vx=0, vy=0, omega=0), "nav_msgs/msg/Odometry")
    for bad in (b"", b"\x00\x01", good[:-9], good + b"\x00" * 16, b"\x00\x01\x00\x00" + b"\xff" * 40,
                b"\x07\x07" + good[2:]):
        with pytest.raises(ValueError, match="malformed"):
            ros2.deserialize(bad, "nav_msgs/msg/Odometry")
    with pytest.raises(ValueError, match="unknown ROS 2 message or service type"):
        ros2.deserialize(good, "nav_msgs/msg/Odometry2")
    with pytest.raises(ValueError, match="is not a"):
        ros2.serialize(ros2.transform(T, x=0, y=0, yaw=0), "nav_msgs/msg/Odometry")
    pose = ros2.pose_with_covariance(T, x=0, y=0, yaw=0, covariance_xy_yaw=np.eye(3))
    pose.pose.covariance = np.zeros(35)
    with pytest.raises(ValueError, match="cannot serialize"):
        ros2.serialize(pose, "geometry_msgs/msg/PoseWithCovarianceStamped")
    pose.pose.covariance, pose.header.stamp.sec = np.zeros(36), 2**40
    with pytest.raises(ValueError, match="cannot serialize"):
        ros2.serialize(pose, "geometry_msgs/msg/PoseWithCovarianceStamped")
    with pytest.raises(ValueError, match="expected a nav_msgs"):
        ros2.odometry_of(ros2.transform(T, x=0, y=0, yaw=0))


# --- a node on Zenoh ----------------------------------------------------------------------------------


@pytest.fixture
def two_sessions():
    from zenoh_procs import free_port

    from fleet import net

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = net.open_session(listen=(endpoint,))
    b = net.open_session(connect=(endpoint,))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def wait_for(condition, seconds: float = 5.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def live_tokens(session) -> list[str]:
    return sorted(str(reply.ok.key_expr) for reply in session.liveliness().get("@ros2_lv/0/**", timeout=2.0)
                  if reply.ok is not None)


def test_nodes_talk_over_zenoh_as_rmw_zenoh_does(two_sessions):
    a, b = two_sessions
    got, arrived = [], threading.Event()
    raw = []  # what any rmw_zenoh subscription sees: the key, CDR and a 33-byte attachment
    b.declare_subscriber("0/robot_7/odom/**", lambda s: raw.append((str(s.key_expr), s.payload.to_bytes(),
                                                                     s.attachment.to_bytes())))
    listener = ros2.Ros2Node(b, "listener")
    listener.subscribe("/robot_7/odom", "nav_msgs/msg/Odometry", lambda m, att: (got.append((m, att)), arrived.set()))
    talker = ros2.Ros2Node(a, "vgm_agent", namespace="/robot_7")
    publisher = talker.publisher("odom", "nav_msgs/msg/Odometry")
    assert publisher.key == ros2.topic_key("/robot_7/odom", "nav_msgs/msg/Odometry")
    assert wait_for(lambda: len(live_tokens(b)) == 4)  # two nodes, a publisher, a subscription
    tokens = [ros2.parse_token(key) for key in live_tokens(b)]
    assert {(t["kind"], t["node_name"], t["namespace"], t.get("topic")) for t in tokens} == {
        ("NN", "listener", "/", None), ("MS", "listener", "/", "/robot_7/odom"),
        ("NN", "vgm_agent", "/robot_7", None), ("MP", "vgm_agent", "/robot_7", "/robot_7/odom")}
    assert {t["zid"] for t in tokens if t["node_name"] == "vgm_agent"} == {str(a.info.zid())}
    mine = [t for t in tokens if t["node_name"] == "vgm_agent"]
    assert {t["node_id"] for t in mine} == {talker.node_id} and len({t["entity_id"] for t in mine}) == 2

    sent = [publisher.publish(ros2.odometry(T + i, x=i, y=0, yaw=0, vx=0.5, vy=0, omega=0), time_ns=T + 10 + i)
            for i in range(2)]
    assert wait_for(lambda: len(got) == 2 and len(raw) == 2)
    assert [att.sequence_number for _, att in got] == [1, 2]
    assert [att for _, att in got] == sent
    assert all(att.source_gid == publisher.gid and att.source_timestamp_ns == T + 10 + i
               for i, (_, att) in enumerate(got))
    assert [ros2.odometry_of(m)[1][0] for m, _ in got] == [0.0, 1.0]
    key, payload, attachment = raw[0]
    assert key == publisher.key and len(attachment) == 33
    assert ros2.odometry_of(ros2.deserialize(payload, "nav_msgs/msg/Odometry"))[0] == T
    assert listener.bad_samples == 0

    talker.close()
    assert wait_for(lambda: len(live_tokens(b)) == 2)  # its node and publisher tokens went
    listener.close()
    listener.close()  # again: nothing


POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"


def test_a_transient_local_topic_reaches_subscriptions_that_join_later(two_sessions):
    """A latched topic, as rmw_zenoh has it: a transient-local subscription that joins after the
    publication gets the last ``depth`` messages (with their attachments), one made before a
    late transient-local publisher gets its cache too, a volatile one joining late gets nothing;
    the tokens say transient local and the depth."""
    a, b = two_sessions
    talker = ros2.Ros2Node(a, "vgm_agent", namespace="/robot_7")
    early_got = []
    early = ros2.Ros2Node(b, "early")
    early.subscribe("/robot_7/amcl_pose", POSE, lambda m, att: early_got.append(att), depth=1, transient_local=True)
    time.sleep(0.5)
    latched = talker.publisher("amcl_pose", POSE, depth=1, transient_local=True)  # after the early subscription
    plain = talker.publisher("odom", "nav_msgs/msg/Odometry")
    sent = [latched.publish(ros2.pose_with_covariance(T + i, x=float(i), y=0.0, yaw=0.0, covariance_xy_yaw=np.eye(3)))
            for i in range(3)]
    plain.publish(ros2.odometry(T, x=0, y=0, yaw=0, vx=0, vy=0, omega=0))
    assert wait_for(lambda: early_got and early_got[-1] == sent[-1])
    time.sleep(0.3)

    late_got, volatile_got = [], []
    late = ros2.Ros2Node(b, "late")
    late.subscribe("/robot_7/amcl_pose", POSE, lambda m, att: late_got.append((ros2.pose_of(m), att)), depth=1,
                   transient_local=True)
    late.subscribe("/robot_7/odom", "nav_msgs/msg/Odometry", lambda m, att: volatile_got.append(att))
    assert wait_for(lambda: late_got)
    time.sleep(0.5)
    assert [att for _, att in late_got] == [sent[-1]]  # depth 1: the last one only
    assert late_got[0][0][1][0] == 2.0  # (stamp, (x, y, yaw), covariance) of the third
    assert volatile_got == []  # a volatile topic keeps nothing for late subscriptions
    profiles = {(t["kind"], t["node_name"], t.get("topic")): t["qos_profile"]
                for t in map(ros2.parse_token, live_tokens(b)) if t["kind"] != "NN"}
    for key in (("MP", "vgm_agent", "/robot_7/amcl_pose"), ("MS", "late", "/robot_7/amcl_pose")):
        assert profiles[key]["durability"] == "transient_local" and profiles[key]["depth"] == 1, key
    assert profiles[("MP", "vgm_agent", "/robot_7/odom")]["durability"] == "volatile"
    for node in (late, early, talker):
        node.close()


def test_a_bad_sample_is_counted_not_raised(two_sessions):
    a, b = two_sessions
    got = []
    listener = ros2.Ros2Node(b, "listener", domain=0)
    listener.subscribe("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", lambda m, att: got.append((m, att)))
    key = ros2.topic_key("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
    message = ros2.pose_with_covariance(T, x=1, y=2, yaw=3, covariance_xy_yaw=np.eye(3))
    good = ros2.serialize(message, "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert wait_for(lambda: len(live_tokens(a)) == 2)
    a.put(key, b"\x00\x01\x00\x00 not a pose")
    a.put(key, good, attachment=b"\x01\x02")  # a good message, a bad attachment
    a.put(key, good)  # no attachment: delivered with None
    assert wait_for(lambda: listener.bad_samples == 2 and len(got) == 1)
    assert "attachment" in listener.last_bad_reason and got[0][1] is None

    def broken(message, attachment):
        raise RuntimeError("a bug in the callback")

    listener.subscribe("/pose2", "geometry_msgs/msg/PoseWithCovarianceStamped", broken)
    assert wait_for(lambda: len(live_tokens(a)) == 3)  # the subscription has reached the other session
    a.put(ros2.topic_key("/pose2", "geometry_msgs/msg/PoseWithCovarianceStamped"), good)
    assert wait_for(lambda: listener.callback_errors == 1)
    listener.close()
    with pytest.raises(ValueError, match="closed"):
        listener.publisher("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped")
