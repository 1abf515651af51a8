"""The ROS 2 bridge's pure parts (ros2_bridge.wire, ros2_bridge.convert) against independent
implementations: REP 2016 hashes computed here and as published, CDR bytes built by hand,
decoded by rosbags and by mcap-ros2-support, the attachment read by zenoh-ext's
deserializer, liveliness tokens written out from the format (no ROS 2 installation exists
here; see tests/ros2_reference.py). Plus the commands' bad-input exit statuses."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import ros2_reference as ref

from fleetlib import keys, msgs, se2
from fleetlib.errors import BridgeError, MessageError
from ros2_bridge import convert, wire

ZID = "7e0a0080737e9fe74e40b101d4cde6f5"


# ---------------------------------------------------------------------------------------------
# Type hashes and keys
# ---------------------------------------------------------------------------------------------


def test_type_hashes_equal_rep2016_rosbags_and_published_values():
    from rosbags.typesys import Stores, get_typestore

    jazzy = get_typestore(Stores.ROS2_JAZZY)
    for t in wire.TYPES:
        h = wire.type_hash(t)
        assert h == jazzy.hash_rihs01(t)
        assert h == ref.rihs01(jazzy, t), t                    # computed here from REP 2016
        for store in (Stores.ROS2_KILTED, Stores.ROS2_LYRICAL):  # one hash for Jazzy, Kilted, Rolling
            assert get_typestore(store).hash_rihs01(t) == h, (t, store)
    for t, h in ref.PUBLISHED_RIHS01.items():
        assert wire.type_hash(t) == h


def test_data_keys():
    tb1 = wire.cmd_vel_topic("turtlebot1")
    assert wire.data_key("rmw_zenoh", tb1, 0) == ref.ISSUE_CMD_VEL_KEY
    assert wire.data_key("rmw_zenoh", tb1, 42).startswith("42/turtlebot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/")
    assert wire.data_key("ros2dds", tb1) == "turtlebot1/cmd_vel"
    t = wire.robot_topics("tb2")
    assert wire.data_key("rmw_zenoh", t["depth"]) == (
        "0/tb2/camera/depth/image_raw/sensor_msgs::msg::dds_::Image_/" + ref.PUBLISHED_RIHS01["sensor_msgs/msg/Image"])
    assert wire.data_key("ros2dds", t["merged_landmarks"]) == "tb2/merged_landmarks"
    assert wire.data_key("rmw_zenoh", wire.TF_TOPIC) == "0/tf/tf2_msgs::msg::dds_::TFMessage_/" + \
        ref.PUBLISHED_RIHS01["tf2_msgs/msg/TFMessage"]
    assert wire.dds_type_name("visualization_msgs/msg/MarkerArray") == "visualization_msgs::msg::dds_::MarkerArray_"
    for bad in (-1, 233, True, 1.0):
        with pytest.raises(BridgeError):
            wire.data_key("rmw_zenoh", tb1, bad)
    with pytest.raises(BridgeError):
        wire.data_key("dds", tb1)
    with pytest.raises(BridgeError):
        wire.dds_type_name("Twist")


def test_ros_names():
    assert [t.name for t in wire.robot_topics("turtlebot1").values()] == [
        "/turtlebot1/odom", "/turtlebot1/camera/image_raw", "/turtlebot1/camera/depth/image_raw", "/turtlebot1/pose",
        "/turtlebot1/landmarks", "/turtlebot1/merged_landmarks", "/turtlebot1/ground_truth"]
    for bad in ("robot-1", "1bot", "", "a/b", "x y"):
        with pytest.raises(BridgeError):
            wire.robot_topics(bad)
    assert wire.ros_frame("world") == "map"
    assert wire.ros_frame("tb3/start") == "tb3/odom"


# ---------------------------------------------------------------------------------------------
# Attachment, tokens, GID
# ---------------------------------------------------------------------------------------------


def test_attachment_matches_zenoh_ext_serialization():
    from zenoh import ZBytes
    from zenoh.ext import Int64, z_deserialize, z_serialize

    gid = bytes(range(16))
    a = wire.attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(a) == 33 and a[16] == 16
    assert a == ref.attachment(7, 1_700_000_000_123_456_789, gid)
    assert a == z_serialize((Int64(7), Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert z_deserialize(tuple[Int64, Int64, bytes], ZBytes(a)) == (7, 1_700_000_000_123_456_789, gid)
    assert wire.parse_attachment(a) == (7, 1_700_000_000_123_456_789, gid)
    for bad in (None, a[:-1], a + b"\0", a[:16] + b"\x0f" + a[17:]):
        with pytest.raises(BridgeError):
            wire.parse_attachment(bad)
    with pytest.raises(BridgeError):
        wire.attachment(1, 2, b"short")


def test_qos_field():
    assert wire.qos_string(wire.Qos()) == "::,10:,:,:,,"
    assert wire.qos_string(wire.Qos(depth=42)) == "::,:,:,:,,"                      # all of rmw_zenoh's defaults
    assert wire.qos_string(wire.Qos(reliability=wire.BEST_EFFORT, depth=5)) == "2::,5:,:,:,,"
    # tf_static's publisher on a running Jazzy system: transient local, depth 1
    assert wire.qos_string(wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=1)) == ":1:,1:,:,:,,"
    assert wire.qos_string(wire.TF_QOS) == "::,100:,:,:,,"


def test_liveliness_tokens_written_out():
    node = wire.NodeId(zid=ZID, domain=0)
    assert wire.node_token(node) == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/mrslam_bridge"
    odom = wire.robot_topics("turtlebot1")["odom"]
    tok = wire.endpoint_token(node, 1, wire.PUBLISHER, odom)
    assert tok == (f"@ros2_lv/0/{ZID}/0/1/MP/%/%/mrslam_bridge/%turtlebot1%odom/nav_msgs::msg::dds_::Odometry_/"
                   f"{ref.PUBLISHED_RIHS01['nav_msgs/msg/Odometry']}/::,10:,:,:,,")
    d = ref.parse_token(tok)
    assert (d["kind"], d["topic"], d["type"], d["namespace"], d["enclave"]) == (
        "MP", "/turtlebot1/odom", "nav_msgs::msg::dds_::Odometry_", "/", "/")
    sub = ref.parse_token(wire.endpoint_token(wire.NodeId(zid=ZID, domain=3, name="n"), 9, wire.SUBSCRIPTION,
                                              wire.cmd_vel_topic("tb")))
    assert (sub["domain"], sub["eid"], sub["kind"], sub["node"], sub["topic"], sub["hash"]) == (
        "3", "9", "MS", "n", "/tb/cmd_vel", ref.PUBLISHED_RIHS01["geometry_msgs/msg/Twist"])
    ns = wire.NodeId(zid=ZID, namespace="/fleet/a", enclave="")
    assert wire.node_token(ns).endswith("/NN/%/%fleet%a/mrslam_bridge")         # '/' as '%', empty as '%'
    with pytest.raises(BridgeError):
        wire.endpoint_token(node, 1, "SS", odom)
    with pytest.raises(BridgeError):
        wire.node_token(wire.NodeId(zid=ZID, name="bad-name"))


def test_gid_is_xxh3_128_of_the_token_little_endian():
    import xxhash

    tok = wire.endpoint_token(wire.NodeId(zid=ZID), 4, wire.PUBLISHER, wire.TF_TOPIC)
    g = wire.gid(tok)
    assert len(g) == 16
    assert g == xxhash.xxh3_128(tok.encode()).digest()[::-1]     # canonical (big-endian) digest, reversed
    assert wire.gid(tok + "x") != g


def test_dds_bridge_token():
    t = wire.dds_bridge_token(ZID, wire.PUBLISHER, wire.robot_topics("turtlebot1")["odom"])
    assert t == (f"@/{ZID}/@ros2_lv/MP/turtlebot1\u00a7odom/nav_msgs\u00a7msg\u00a7Odometry/"
                 f":1:0:0,10:typehash={ref.PUBLISHED_RIHS01['nav_msgs/msg/Odometry']};")


# ---------------------------------------------------------------------------------------------
# CDR
# ---------------------------------------------------------------------------------------------


def test_twist_cdr_is_the_bytes_by_hand_both_ways():
    tw = convert.twist_of_cmd(msgs.CmdVel(linear=0.25, angular=-0.5))
    b = wire.cdr_encode(tw, wire.TWIST)
    assert b == ref.twist_cdr(0.25, -0.5)
    assert b[:4] == wire.CDR_LE_HEADER == b"\x00\x01\x00\x00"
    back = ref.decoder("geometry_msgs/Twist")(b)
    assert (back.linear.x, back.angular.z) == (0.25, -0.5)
    cmd = convert.cmd_of_twist(wire.cdr_decode(ref.twist_cdr(0.1, 0.2), wire.TWIST), 3.5)
    assert (cmd.linear, cmd.angular, cmd.stamp, cmd.schema) == (0.1, 0.2, 3.5, "CmdVel/1")
    for bad in (b"", b"\x00\x01\x00\x00" + b"\0" * 10, b"xyz" * 20):
        with pytest.raises(BridgeError):
            wire.cdr_decode(bad, wire.TWIST)
    nan = wire.cdr_decode(ref.twist_cdr(float("nan"), 0.0), wire.TWIST)
    with pytest.raises(BridgeError):
        convert.cmd_of_twist(nan, 0.0)


def _translate(key, m, tr=None):
    tr = tr or convert.Translator({"tb1": [1.0, 2.0, 0.5]}, mount_height_m=0.3)
    return {o.topic.name: o for o in tr.translate(key, msgs.encode(m))}


def test_odometry_and_tf_decode_with_rosbags_and_mcap_ros2():
    m = msgs.Odom(stamp=12.25, pose=[0.4, -0.3, 1.2], twist=[0.2, -0.7], seq=5)
    out = _translate(keys.odom("tb1"), m)
    assert set(out) == {"/tb1/odom", "/tf"}
    b = wire.cdr_encode(out["/tb1/odom"].msg, wire.ODOMETRY)
    for d in (wire.cdr_decode(b, wire.ODOMETRY), ref.decoder("nav_msgs/Odometry")(b)):
        assert (d.header.stamp.sec, d.header.stamp.nanosec) == (12, 250_000_000)
        assert (d.header.frame_id, d.child_frame_id) == ("tb1/odom", "tb1/base_link")
        p, q = d.pose.pose.position, d.pose.pose.orientation
        assert (p.x, p.y, p.z) == (0.4, -0.3, 0.0)
        assert math.isclose(2 * math.atan2(q.z, q.w), 1.2, abs_tol=1e-12) and q.x == q.y == 0.0
        assert (d.twist.twist.linear.x, d.twist.twist.angular.z) == (0.2, -0.7)
    tf = wire.cdr_decode(wire.cdr_encode(out["/tf"].msg, wire.TF_MESSAGE), wire.TF_MESSAGE)
    chain = {(t.header.frame_id, t.child_frame_id): t.transform for t in tf.transforms}
    assert set(chain) == {("map", "tb1/odom"), ("tb1/odom", "tb1/base_link"), ("tb1/base_link", "tb1/camera_optical")}

    def planar(tr):
        return np.array([tr.translation.x, tr.translation.y, 2 * math.atan2(tr.rotation.z, tr.rotation.w)])

    # map -> base_link through the chain is the start pose composed with odometry
    world = se2.compose(planar(chain[("map", "tb1/odom")]), planar(chain[("tb1/odom", "tb1/base_link")]))
    assert np.allclose(world, se2.compose(np.array([1.0, 2.0, 0.5]), np.array([0.4, -0.3, 1.2])), atol=1e-12)
    cam = chain[("tb1/base_link", "tb1/camera_optical")]
    q = np.array([cam.rotation.x, cam.rotation.y, cam.rotation.z, cam.rotation.w])
    # the optical z axis (forward) is base x, optical x (right) is base -y
    assert np.allclose(_rotate(q, [0, 0, 1]), [1, 0, 0]) and np.allclose(_rotate(q, [1, 0, 0]), [0, -1, 0])
    assert cam.translation.z == 0.3
    # no start pose for a robot: no map -> odom
    tf2 = _translate(keys.odom("tb1"), m, convert.Translator({}))["/tf"].msg
    assert [t.header.frame_id for t in tf2.transforms] == ["tb1/odom", "tb1/base_link"]


def _rotate(q, v):
    x, y, z, w = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return R @ np.asarray(v, dtype=float)


def test_images_rgb8_and_32fc1():
    rng = np.random.default_rng(3)
    w, h = 8, 6
    rgb = rng.integers(0, 256, size=w * h * 3, dtype=np.uint8).tobytes()
    depth = rng.uniform(0.5, 5.0, size=w * h).astype("<f4")
    m = msgs.Camera(stamp=1.0, width=w, height=h, rgb=rgb, depth=depth.tobytes(), fx=5, fy=5, cx=4, cy=3)
    out = _translate(keys.camera("tb1"), m)
    bi = wire.cdr_encode(out["/tb1/camera/image_raw"].msg, wire.IMAGE)
    bd = wire.cdr_encode(out["/tb1/camera/depth/image_raw"].msg, wire.IMAGE)
    for dec in (lambda b: wire.cdr_decode(b, wire.IMAGE), ref.decoder("sensor_msgs/Image")):
        i, d = dec(bi), dec(bd)
        assert (i.encoding, i.width, i.height, i.step, i.is_bigendian) == ("rgb8", w, h, w * 3, 0)
        assert bytes(i.data) == rgb
        assert (d.encoding, d.step, d.header.frame_id) == ("32FC1", w * 4, "tb1/camera_optical")
        assert np.array_equal(np.frombuffer(bytes(d.data), dtype="<f4"), depth)


def test_pose_covariance_markers_truth_clock_with_rosbags():
    cov = [[0.04, 0.01, 0.002], [0.01, 0.09, 0.003], [0.002, 0.003, 0.01]]
    out = _translate(keys.pose("tb1"), msgs.PoseEstimate(stamp=2.0, frame="tb1/start", pose=[1, 2, 3], pose_cov=cov))
    p = wire.cdr_decode(wire.cdr_encode(out["/tb1/pose"].msg, wire.POSE_COV), wire.POSE_COV)
    assert p.header.frame_id == "tb1/odom"
    C = np.asarray(p.pose.covariance).reshape(6, 6)
    assert np.array_equal(C[np.ix_([0, 1, 5], [0, 1, 5])], np.asarray(cov))
    assert np.count_nonzero(C) == 9
    out = _translate(keys.truth("tb1"), msgs.Truth(stamp=2.5, pose=[-1, 0.5, -2.0]))
    g = wire.cdr_decode(wire.cdr_encode(out["/tb1/ground_truth"].msg, wire.POSE_STAMPED), wire.POSE_STAMPED)
    assert g.header.frame_id == "map" and g.pose.position.x == -1.0
    out = _translate(keys.SIM_CLOCK, msgs.Clock(stamp=7.000000001))
    c = wire.cdr_decode(wire.cdr_encode(out["/clock"].msg, wire.CLOCK), wire.CLOCK)
    assert (c.clock.sec, c.clock.nanosec) == (7, 1)
    lms = [msgs.LandmarkEstimate(id=4, mean=[1.0, 2.0], cov=[[0.04, 0.0], [0.0, 0.01]]),
           msgs.LandmarkEstimate(id=9, mean=[-1.0, 0.0], cov=[[0.02, 0.01], [0.01, 0.02]])]
    m = msgs.Merged(stamp=3.0, frame="world", pose=[0, 0, 0], pose_cov=np.eye(3).tolist(), landmarks=lms,
                    merged_with=["tb2"], T_self_peer={"tb2": [0, 0, 0]})
    out = _translate(keys.merged("tb1"), m)
    ma = wire.cdr_decode(wire.cdr_encode(out["/tb1/merged_landmarks"].msg, wire.MARKER_ARRAY), wire.MARKER_ARRAY)
    M = wire.typestore().types["visualization_msgs/msg/Marker"]
    assert ma.markers[0].action == M.DELETEALL
    by = {(mk.ns, mk.id): mk for mk in ma.markers[1:]}
    assert set(by) == {(ns, i) for ns in ("cov95", "mean", "id") for i in (4, 9)}
    assert all(mk.header.frame_id == "map" for mk in ma.markers)
    e = by[("cov95", 4)]
    assert e.type == M.CYLINDER and (e.pose.position.x, e.pose.position.y) == (1.0, 2.0)
    assert math.isclose(e.scale.x, 2 * math.sqrt(5.991464547107979 * 0.04), rel_tol=1e-12)
    assert math.isclose(e.scale.y, 2 * math.sqrt(5.991464547107979 * 0.01), rel_tol=1e-12)
    assert by[("id", 9)].text == "9" and by[("id", 9)].type == M.TEXT_VIEW_FACING
    assert all(mk.pose.orientation.w != 0 or mk.pose.orientation.z != 0 for mk in ma.markers)


@pytest.mark.parametrize("angle", [0.0, 0.4, 1.3, -2.0])
def test_ellipse_boundary_is_the_95_percent_contour(angle):
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    cov = R @ np.diag([0.09, 0.01]) @ R.T
    major, minor, yaw = convert.ellipse(cov)
    Rm = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    inv = np.linalg.inv(cov)
    for phi in np.linspace(0, 2 * math.pi, 13):
        p = Rm @ np.array([major / 2 * math.cos(phi), minor / 2 * math.sin(phi)])
        assert math.isclose(p @ inv @ p, 5.991464547107979, rel_tol=1e-9)    # chi2(2 dof) at 95 %
    assert math.isclose(5.991464547107979, -2 * math.log(0.05), rel_tol=1e-15)


def test_translator_skips_and_rejects():
    tr = convert.Translator({"tb1": [0, 0, 0]})
    odom = msgs.encode(msgs.Odom(stamp=1.0, pose=[0, 0, 0], twist=[0, 0]))
    assert tr.translate("robot/tb1/detections", odom) == []
    assert tr.translate("robot/tb1/cmd_vel", msgs.encode(msgs.CmdVel(linear=0.1, angular=0))) == []   # live: input only
    assert tr.translate("robot/bad-name/odom", odom) == []
    assert [o.topic.name for o in tr.translate(keys.odom("tb1"), odom, wanted=lambda t: t.name == "/tf")] == ["/tf"]
    assert [o.stamp for o in tr.translate(keys.odom("tb1"), odom, stamp=99.0)] == [99.0, 99.0]
    with pytest.raises(MessageError):
        tr.translate(keys.odom("tb1"), b"\x93garbage")
    with pytest.raises(MessageError):
        tr.translate(keys.odom("tb1"), msgs.encode(msgs.Odom(stamp=1.0, pose=[0, 0], twist=[0, 0])))
    bad_lm = msgs.Map(stamp=1.0, frame="world", pose=[0, 0, 0], pose_cov=np.eye(3).tolist(),
                      landmarks=[msgs.LandmarkEstimate(id=1, mean=[0.0], cov=[[1.0]])])
    with pytest.raises(BridgeError):
        tr.translate(keys.map_("tb1"), msgs.encode(bad_lm))
    bag = convert.Translator({}, include_cmd_vel=True)
    (o,) = bag.translate(keys.cmd_vel("tb1"), msgs.encode(msgs.CmdVel(stamp=4.0, linear=0.1, angular=-0.2)))
    assert wire.cdr_encode(o.msg, wire.TWIST) == ref.twist_cdr(0.1, -0.2) and o.topic.name == "/tb1/cmd_vel"


def test_stamps():
    t = convert.time_msg(2.9999999999)
    assert (t.sec, t.nanosec) == (3, 0)
    t = convert.time_msg(-1.0)
    assert (t.sec, t.nanosec) == (0, 0)
    t = convert.time_msg(1.5)
    assert (t.sec, t.nanosec) == (1, 500_000_000)


# ---------------------------------------------------------------------------------------------
# Bad input to the commands (no sessions are opened: they exit first)
# ---------------------------------------------------------------------------------------------


def test_commands_bad_input_exit_2(tmp_path, capsys):
    from fleet import cli

    f = tmp_path / "fleet.toml"
    f.write_text('[[robots]]\nname = "tb1"\npose = [0.0, 0.0, 0.0]\n\n[[robots]]\nname = "tb-2"\npose = [1.0, 0.0, 0.0]\n')
    assert cli.main(["ros2", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"{f}:6: robots[1].name:" in err and "tb-2" in err
    assert cli.main(["up", str(f), "--ros2", "--run-dir", str(tmp_path / "run")]) == 2
    assert not (tmp_path / "run").exists()
    ok = tmp_path / "ok.toml"
    ok.write_text('[[robots]]\nname = "tb1"\npose = [0.0, 0.0, 0.0]\n')
    assert cli.main(["ros2", str(ok), "--domain", "500"]) == 2
    assert cli.main(["ros2", str(ok), "--format", "dds"]) == 2
    assert cli.main(["ros2", str(ok), "--connect", "127.0.0.1:7447"]) == 2
    assert cli.main(["ros2", str(ok), "--fleet-connect", "nowhere"]) == 2
    assert cli.main(["ros2", str(tmp_path / "missing.toml")]) == 2
    assert cli.main(["export", "ros2bag", str(tmp_path), "-o", str(tmp_path / "bag")]) == 2   # no recording.mcap
    assert cli.main(["export", "zip", str(tmp_path), "-o", str(tmp_path / "bag")]) == 2
    (tmp_path / "recording.mcap").write_bytes(b"not an mcap file")
    (tmp_path / "keep").mkdir()
    assert cli.main(["export", "ros2bag", str(tmp_path), "-o", str(tmp_path / "keep")]) == 2       # not a bag: kept
    assert (tmp_path / "keep").is_dir()
    assert cli.main(["export", "ros2bag", str(tmp_path), "-o", str(tmp_path / "bag")]) == 2        # corrupt recording
    assert "recording.mcap" in capsys.readouterr().err and not (tmp_path / "bag").exists()
    assert cli.main(["ros2", "--help"]) == 0 and cli.main(["export", "--help"]) == 0


def test_pure_modules_import_without_zenoh():
    import subprocess

    code = "import sys; sys.modules['zenoh'] = None\nimport ros2_bridge.wire, ros2_bridge.convert, ros2_bridge.bag\n"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
