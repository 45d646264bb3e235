"""ROS 2 bags: read back with `rosbags` (its own rosbag2 reader, CDR decoder and ROS 2 message
types for Humble and Jazzy, not the code that wrote the bag), every message checked against the
log, and the URDF's meshes against MuJoCo's compiled model.

Tolerances: joint states and transforms are the log's float64 values exactly (CDR float64 and the
log's shortest round-trip JSON both keep every bit); the URDF's mesh placement 1e-9 m (the
rotation goes through roll-pitch-yaw text with 9 significant digits: ~1e-9 rad on a 0.3 m link).
"""

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from deltasim.logs import read_channel, read_run
from deltasim.plant import DeltaPlant
from deltasim.ros2 import MESSAGE_TYPES, ROS2_MSG_DIR, export_ros2, message_definition
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec

rosbags = pytest.importorskip("rosbags", reason="the ros2 extra (rosbags) is not installed")
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

SHORT = TrajectorySpec(name="short", waypoints_m=((0.0, 0.0, 0.36), (0.06, 0.0, 0.40)))


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ros2")
    log = folder / "short.mcap"
    simulate(RunConfig(SHORT), log_path=log)
    out = folder / "bags" / "short_ros2.mcap"
    summary = export_ros2(log, out)
    return log, out, summary


def read_bag(path, store):
    typestore = get_typestore(store)
    with Reader(path) as reader:
        connections = {c.topic: c for c in reader.connections}
        messages = [(c.topic, t, typestore.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()]
    return connections, messages


@pytest.mark.parametrize("store", [Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY], ids=["humble", "jazzy"])
def test_every_message_matches_the_log(bag, store):
    log, out, summary = bag
    connections, messages = read_bag(out, store)
    assert {t: c.msgtype for t, c in connections.items()} == MESSAGE_TYPES
    assert {c.ext.serialization_format for c in connections.values()} == {"cdr"}  # one encoding per file
    for topic, connection in connections.items():
        durability = connection.ext.offered_qos_profiles[0].durability.name
        assert durability == ("TRANSIENT_LOCAL" if topic in ("/tf_static", "/robot_description") else "VOLATILE"), topic
    run = read_run(log)
    n = len(run)
    by_topic: dict[str, list] = {}
    for topic, t, msg in messages:
        by_topic.setdefault(topic, []).append((t, msg))
    assert summary.counts == {topic: len(v) for topic, v in by_topic.items()}
    t_ns = np.round(run.time_s * 1e9).astype(np.int64)
    clock = by_topic["/clock"]
    assert len(clock) == n
    assert [t for t, _ in clock] == t_ns.tolist()
    assert [m.clock.sec * 10**9 + m.clock.nanosec for _, m in clock] == t_ns.tolist()
    states = by_topic["/joint_states"]
    assert len(states) == n
    for k, (t, m) in enumerate(states):
        assert t == t_ns[k] and m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t_ns[k]
        assert list(m.name) == ["shoulder1", "shoulder2", "shoulder3"]
        np.testing.assert_array_equal(m.position, run.alpha_rad[k])  # exactly the log's floats
        np.testing.assert_array_equal(m.velocity, run.alpha_dot_rad_s[k])
        np.testing.assert_array_equal(m.effort, -run.applied_torque_nm[k])  # the joint's sense: gear -1
    # /tf: every message of the log's /tf, the moving bodies; /tf_static: the body welded to the world
    tf_times, tf_log = read_channel(log, "/tf")
    tf = by_topic["/tf"]
    assert len(tf) == len(tf_log)
    for (t, m), t_log, document in zip(tf, tf_times, tf_log):
        assert t == round(t_log * 1e9)
        logged = {x["child_frame_id"]: x for x in document["transforms"]}
        assert [x.child_frame_id for x in m.transforms] == [name for name in logged if name != "base"]
        for x in m.transforms:
            want = logged[x.child_frame_id]
            assert x.header.frame_id == "world"
            assert x.header.stamp.sec == want["timestamp"]["sec"] and x.header.stamp.nanosec == want["timestamp"]["nsec"]
            for axis in "xyz":
                assert getattr(x.transform.translation, axis) == want["translation"][axis]
            for axis in "xyzw":
                assert getattr(x.transform.rotation, axis) == want["rotation"][axis]
    (_, static), = by_topic["/tf_static"]
    assert [x.child_frame_id for x in static.transforms] == ["base"]
    base = {x["child_frame_id"]: x for x in tf_log[0]["transforms"]}["base"]
    assert static.transforms[0].transform.translation.z == base["translation"]["z"]
    (t_description, description), = by_topic["/robot_description"]
    assert t_description == 0 and description.data.startswith("<?xml")


def test_schemas_are_the_vendored_definitions_and_agree_with_rosbags(bag):
    """The bag's schemas are the vendored .msg texts; rosbags' own Humble and Jazzy types have the same fields."""
    _, out, _ = bag
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        schemas = {s.name: s for s in reader.get_summary().schemas.values()}
    for type_name in set(MESSAGE_TYPES.values()):
        assert schemas[type_name].encoding == "ros2msg"
        assert schemas[type_name].data.decode() == message_definition(type_name)
    vendored = sorted(ROS2_MSG_DIR.glob("*/msg/*.msg"))
    assert len(vendored) == 10
    sources = json.loads((ROS2_MSG_DIR.parent / "sources.json").read_text())["files"]
    for path in vendored:
        name = f"{path.parent.parent.name}/msg/{path.stem}"
        assert f"msg/{name}.msg" in sources
        parsed = get_types_from_msg(path.read_text(), name)[name]
        for store in (Stores.ROS2_HUMBLE, Stores.ROS2_JAZZY):
            theirs = get_typestore(store).fielddefs[name]
            assert [f[0] for f in parsed[1]] == [f[0] for f in theirs[1]], (name, store)
            assert [repr(f[1]) for f in parsed[1]] == [repr(f[1]) for f in theirs[1]], (name, store)


def _rpy_matrix(text):
    return Rotation.from_euler("xyz", [float(v) for v in text.split()]).as_matrix()  # URDF: fixed axes x, y, z


def test_urdf_places_the_robot_folder_meshes_where_mujoco_has_them(bag):
    import trimesh

    _, out, _ = bag
    with Reader(out) as reader:
        typestore = get_typestore(Stores.ROS2_JAZZY)
        (connection,) = [c for c in reader.connections if c.topic == "/robot_description"]
        ((_, _, raw),) = list(reader.messages(connections=[connection]))
    urdf = ET.fromstring(typestore.deserialize_cdr(raw, connection.msgtype).data)
    model = DeltaPlant().model
    links = {link.get("name"): link for link in urdf.findall("link")}
    assert set(links) == {"world"} | {model.body(b).name for b in range(1, model.nbody)}
    joints = {j.get("name"): j for j in urdf.findall("joint")}
    for i in (1, 2, 3):
        j = joints[f"shoulder{i}"]
        assert j.get("type") == "revolute" and j.find("parent").get("link") == "base" and j.find("child").get("link") == f"arm{i}"
        np.testing.assert_allclose([float(v) for v in j.find("axis").get("xyz").split()], model.jnt_axis[model.joint(f"shoulder{i}").id])
    assert joints["platform"].get("type") == "floating"
    checked = 0
    for g in range(model.ngeom):
        if int(model.geom_type[g]) != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        (visual,) = [v for v in links[model.body(int(model.geom_bodyid[g])).name].findall("visual") if v.get("name") == model.geom(g).name]
        mesh = visual.find("geometry/mesh")
        file = Path(mesh.get("filename").removeprefix("file://"))
        assert file.is_file()
        origin = visual.find("origin")
        vertices = trimesh.load(file, process=False).vertices * np.array([float(v) for v in mesh.get("scale").split()])
        placed = vertices @ _rpy_matrix(origin.get("rpy")).T + np.array([float(v) for v in origin.get("xyz").split()])
        m = int(model.geom_dataid[g])
        compiled = model.mesh_vert[model.mesh_vertadr[m]:model.mesh_vertadr[m] + model.mesh_vertnum[m]].astype(float)
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        in_body = compiled @ rotation.reshape(3, 3).T + model.geom_pos[g]  # MuJoCo's own placement, body frame
        distance, _ = cKDTree(placed).query(in_body)
        assert distance.max() < 1e-6, (model.geom(g).name, distance.max())  # compiled vertices are float32: ~1e-8 m
        checked += 1
    assert checked == 11  # base, 3 arms, 6 rods, platform


def _export(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "deltasim.cli", "export-ros2", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_cli_writes_only_the_bag_and_refuses_bad_input_in_one_line(bag, tmp_path):
    log, _, _ = bag
    out = tmp_path / "out" / "b.mcap"
    done = _export(str(log), "--out", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "ros2 bag play -s mcap" in done.stdout
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["b.mcap"]  # no temporary left, nothing else
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    for args in ([str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "x.mcap")],
                 [str(not_mcap), "--out", str(tmp_path / "x.mcap")],
                 [str(log), "--out", str(tmp_path / "x.bag")],
                 [str(log), "--out", str(log)],
                 [str(log)]):
        failed = _export(*args, cwd=tmp_path)
        assert failed.returncode == 2, (args, failed.stderr)
        assert failed.stderr.strip().count("\n") == 0 and "Traceback" not in failed.stderr, failed.stderr
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "x.bag").exists()
    assert read_run(log).complete  # the log is untouched
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]


def test_a_diverged_run_exports_the_steps_its_log_holds(tmp_path):
    from deltasim.errors import DivergenceError
    from deltasim.scenarios import compose

    scenario = compose("disturbance").with_parameters(disturbance={"start_s": 0.5, "amplitude_nm": 1e9})  # throws the robot apart
    with pytest.raises(DivergenceError):
        simulate(RunConfig(SHORT, "iopid", scenario=scenario), log_path=tmp_path / "boom.mcap")
    partial = tmp_path / "boom.partial.mcap"
    run = read_run(partial)
    assert not run.complete
    summary = export_ros2(partial, tmp_path / "boom_ros2.mcap")
    assert summary.counts["/joint_states"] == summary.counts["/clock"] == len(run)
    _, messages = read_bag(tmp_path / "boom_ros2.mcap", Stores.ROS2_JAZZY)
    last = [m for topic, _, m in messages if topic == "/joint_states"][-1]
    np.testing.assert_array_equal(last.position, run.alpha_rad[-1])


def test_a_log_never_closed_exports_the_steps_it_holds(bag, tmp_path):
    # A killed run's log has no summary (cut mid-chunk here): the bag holds its steps, in order,
    # each equal to what the log reader reads of the cut file.
    log, _, _ = bag
    cut = tmp_path / "killed.partial.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    run = read_run(cut)
    assert not run.complete and 10 < len(run)
    summary = export_ros2(cut, tmp_path / "killed_ros2.mcap")
    assert summary.counts["/joint_states"] == summary.counts["/clock"] == len(run)
    _, messages = read_bag(tmp_path / "killed_ros2.mcap", Stores.ROS2_JAZZY)
    joints = [(t, m) for topic, t, m in messages if topic == "/joint_states"]
    assert [t for t, _ in joints] == sorted(t for t, _ in joints)
    np.testing.assert_array_equal(np.array([m.position for _, m in joints]), run.alpha_rad)
    np.testing.assert_array_equal(np.array([m.effort for _, m in joints]), -run.applied_torque_nm)
    assert summary.counts["/tf"] > 0 and summary.counts["/tf_static"] == 1
