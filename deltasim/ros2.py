"""A run log as a ROS 2 bag: ``deltasim export-ros2 LOG --out BAG.mcap``, for ``ros2 bag play``.

The bag is one MCAP file in rosbag2's layout (profile ``ros2``, schemas ``ros2msg``, every
message CDR-encoded: rosbag2 wants one serialisation format per file), written without ROS:

================  =============================  ===============================================
topic             type                           what
================  =============================  ===============================================
``/clock``        rosgraph_msgs/msg/Clock        the simulation time of every control step (1 kHz)
``/joint_states`` sensor_msgs/msg/JointState     every control step: ``shoulder1..3`` position
                                                 α (rad), velocity α̇ (rad/s) and effort, the
                                                 torque the motor applied (N·m), all in the
                                                 MuJoCo joint's own sense (below)
``/tf``           tf2_msgs/msg/TFMessage         at the log's /tf rate (50 Hz): ``world`` → every
                                                 moving body (``arm1`` ... ``platform``), MuJoCo's
                                                 poses as simulated
``/tf_static``    tf2_msgs/msg/TFMessage         once, latched: ``world`` → the bodies welded to
                                                 the world (``base``)
``/robot_description``  std_msgs/msg/String      once, latched: a URDF of the MuJoCo model
================  =============================  ===============================================

Times: every message's log time and header stamp is the simulation time (from 0, as in the log),
so play it with ``ros2 bag play -s mcap BAG.mcap --clock`` or rely on its ``/clock`` and set
``use_sim_time`` on the nodes that listen.

Joint sense: position and velocity are MuJoCo's ``qpos``/``qvel`` of the hinge (axis −y of the
arm's frame), which is the paper's α, positive downward. The motors act through a gear of −1
(the paper's τ lifts the arm), so the effort along the joint is −τ_applied.

The description is a URDF, because that is what ROS tools read (RViz's RobotModel, MoveIt,
robot_state_publisher); an MJCF would not be understood. URDF holds trees only, so the delta's
closed loops are given as MuJoCo's own tree: the base fixed to ``world``, the shoulders
``revolute`` (axis and limits from the model), the rods' ball joints and the platform's free
joint ``floating`` (URDF has no ball joint); the loops are closed by the poses on ``/tf``, which
hold every link, so RViz draws the robot from ``/tf`` and the description alone (do not run
robot_state_publisher on the bag: it would publish the shoulders' frames a second time). Visuals
are the robot folder's STL meshes, referenced as ``file://`` URIs (absolute paths on the machine
that exported the bag) and placed so that they coincide with MuJoCo's compiled meshes.

Writing: `mcap.writer.Writer` lays out the file (channels carry rosbag2's
``offered_qos_profiles``: reliable, volatile for the streams; transient local with depth 1 for
``/tf_static`` and ``/robot_description``, so late subscribers such as RViz get them), and the
CDR encoders are mcap-ros2-support's (`mcap_ros2._dynamic.serialize_dynamic`, the function its
own `mcap_ros2.writer.Writer` uses; that writer cannot set channel metadata). The message
definitions are the ROS 2 Jazzy ones, vendored in ``deltasim/data/ros2/msg`` (their sources in
``sources.json``; Humble's are the same apart from comments). The log is read message by message
in time order (bounded memory), and the bag is written under a temporary name in the output
folder and renamed when complete.

References
----------
rosbag2 MCAP storage, https://github.com/ros2/rosbag2/tree/jazzy/rosbag2_storage_mcap;
MCAP ROS 2 profile, https://mcap.dev/spec/registry#ros2
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from deltasim.errors import ConfigError, LogError
from deltasim.resources import data_path

__all__ = [
    "MESSAGE_TYPES",
    "ROS2_MSG_DIR",
    "BagSummary",
    "export_ros2",
    "message_definition",
    "urdf_of_model",
]

ROS2_MSG_DIR = data_path("ros2") / "msg"
CLOCK_TOPIC, JOINT_STATES_TOPIC, TF_TOPIC, TF_STATIC_TOPIC, DESCRIPTION_TOPIC = (
    "/clock", "/joint_states", "/tf", "/tf_static", "/robot_description")
MESSAGE_TYPES = {
    CLOCK_TOPIC: "rosgraph_msgs/msg/Clock",
    JOINT_STATES_TOPIC: "sensor_msgs/msg/JointState",
    TF_TOPIC: "tf2_msgs/msg/TFMessage",
    TF_STATIC_TOPIC: "tf2_msgs/msg/TFMessage",
    DESCRIPTION_TOPIC: "std_msgs/msg/String",
}
"""topic -> ROS 2 message type of every topic in a bag."""
SHOULDER_JOINTS = ("shoulder1", "shoulder2", "shoulder3")
WORLD_FRAME = "world"
BAG_PROFILE = "ros2"
"""The MCAP profile of a ROS 2 bag (rosbag2's MCAP storage plugin)."""
_NS_PER_S = 1_000_000_000
_SEPARATOR = "=" * 80


# -- message definitions ------------------------------------------------------------------
def _msg_text(type_name: str) -> str:
    package, _, name = type_name.split("/")
    path = ROS2_MSG_DIR / package / "msg" / f"{name}.msg"
    try:
        return path.read_text()
    except OSError as exc:
        raise FileNotFoundError(f"ROS 2 message definition {type_name} not readable at {path}: {exc}") from None


def _dependencies(text: str, package: str) -> list[str]:
    """The message types a .msg text refers to (``pkg/msg/Name``), in order of first use."""
    builtins = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
                "int64", "uint64", "string", "wstring"}
    found: list[str] = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = line.split()[0].split("[", 1)[0].split("<=", 1)[0]
        if field_type in builtins:
            continue
        pkg, _, name = field_type.rpartition("/")
        full = f"{pkg or package}/msg/{name}"
        if full not in found:
            found.append(full)
    return found


def message_definition(type_name: str) -> str:
    """The full definition of a ROS 2 message type as rosbag2 stores it (``ros2msg``): its .msg
    text, then each type it uses, depth first, after a line of ``=`` and ``MSG: pkg/Name``."""
    text = _msg_text(type_name)
    seen: list[str] = []
    stack = list(reversed(_dependencies(text, type_name.split("/")[0])))
    while stack:
        dependency = stack.pop()
        if dependency in seen:
            continue
        seen.append(dependency)
        stack.extend(reversed(_dependencies(_msg_text(dependency), dependency.split("/")[0])))
    parts = [text.rstrip("\n")]
    for dependency in seen:
        package, _, name = dependency.split("/")
        parts.append(f"{_SEPARATOR}\nMSG: {package}/{name}\n{_msg_text(dependency).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"


# -- QoS as rosbag2 records it (metadata version 8: numbers, read by Humble and Jazzy) -----
_INFINITE = "{sec: 2147483647, nsec: 4294967295}"


def _qos_yaml(transient_local: bool) -> str:
    # history 1 keep last, reliability 1 reliable, durability 1 transient local / 2 volatile, liveliness 1 automatic
    return (f"- history: 1\n  depth: {1 if transient_local else 10}\n  reliability: 1\n  durability: {1 if transient_local else 2}\n"
            f"  deadline: {_INFINITE}\n  lifespan: {_INFINITE}\n  liveliness: 1\n"
            f"  liveliness_lease_duration: {_INFINITE}\n  avoid_ros_namespace_conventions: false")


LATCHED_TOPICS = frozenset({TF_STATIC_TOPIC, DESCRIPTION_TOPIC})


# -- the robot's description --------------------------------------------------------------
def _quat_to_rpy(q_wxyz: np.ndarray) -> tuple[float, float, float]:
    """URDF's fixed-axis roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a unit quaternion."""
    w, x, y, z = (float(v) for v in q_wxyz / np.linalg.norm(q_wxyz))
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _origin(parent: ET.Element, pos, quat_wxyz) -> None:
    ET.SubElement(parent, "origin", xyz=" ".join(f"{v:.9g}" for v in pos),
                  rpy=" ".join(f"{v:.9g}" for v in _quat_to_rpy(np.asarray(quat_wxyz, float))))


def _mesh_files(model_dir: Path) -> dict[str, tuple[Path, np.ndarray]]:
    """Mesh name -> (file, scale) as the robot folder's MJCF names them."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(model_dir / "scene.xml"))
    meshdir = model_dir / (spec.meshdir or "")
    return {mesh.name: ((meshdir / mesh.file).resolve(), np.asarray(mesh.scale, float)) for mesh in spec.meshes}


def urdf_of_model(model, model_dir: str | os.PathLike, name: str = "delta") -> str:
    """A URDF of a MuJoCo model (see the module's notes): links named after the bodies, MuJoCo's
    tree of joints, the visual geoms (group <= 2) as meshes and primitives."""
    import mujoco

    meshes = _mesh_files(Path(model_dir))
    robot = ET.Element("robot", name=name)
    ET.SubElement(robot, "link", name=WORLD_FRAME)
    for b in range(1, model.nbody):
        link = ET.SubElement(robot, "link", name=model.body(b).name)
        for g in np.flatnonzero(model.geom_bodyid == b):
            if int(model.geom_group[g]) > 2:
                continue
            kind = int(model.geom_type[g])
            size = model.geom_size[g]
            pos, quat = model.geom_pos[g].copy(), model.geom_quat[g].copy()
            shape: tuple[str, dict[str, str]] | None = None
            if kind == mujoco.mjtGeom.mjGEOM_MESH:
                mesh = int(model.geom_dataid[g])
                file, scale = meshes[model.mesh(mesh).name]
                # MuJoCo re-centres a mesh on its inertia frame (mesh_pos, mesh_quat: v_file = R_m v + p_m);
                # the file's frame in the body is the geom's pose composed with the inverse of that.
                inverse = np.zeros(4)
                mujoco.mju_negQuat(inverse, model.mesh_quat[mesh])
                file_quat = np.zeros(4)
                mujoco.mju_mulQuat(file_quat, quat, inverse)
                offset = np.zeros(3)
                mujoco.mju_rotVecQuat(offset, model.mesh_pos[mesh], file_quat)
                pos, quat = pos - offset, file_quat
                shape = ("mesh", {"filename": file.as_uri(), "scale": " ".join(f"{v:.9g}" for v in scale)})
            elif kind == mujoco.mjtGeom.mjGEOM_BOX:
                shape = ("box", {"size": " ".join(f"{2 * v:.9g}" for v in size)})
            elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
                shape = ("cylinder", {"radius": f"{size[0]:.9g}", "length": f"{2 * size[1]:.9g}"})
            elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
                shape = ("sphere", {"radius": f"{size[0]:.9g}"})
            if shape is None:
                continue
            visual = ET.SubElement(link, "visual", name=model.geom(g).name or f"geom{g}")
            _origin(visual, pos, quat)
            geometry = ET.SubElement(visual, "geometry")
            ET.SubElement(geometry, shape[0], attrib=shape[1])
            mat = int(model.geom_matid[g])
            rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
            material = ET.SubElement(visual, "material", name=model.material(mat).name if mat >= 0 else f"geom{g}")
            ET.SubElement(material, "color", rgba=" ".join(f"{v:.4g}" for v in rgba))
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        joints = [j for j in range(model.njnt) if int(model.jnt_bodyid[j]) == b]
        child = model.body(b).name
        if not joints:
            joint_kind, joint_name = "fixed", f"{child}_fixed"
        elif int(model.jnt_type[joints[0]]) == mujoco.mjtJoint.mjJNT_HINGE:
            joint_kind, joint_name = "revolute", model.joint(joints[0]).name
        else:  # ball or free: URDF has no ball joint
            joint_kind, joint_name = "floating", model.joint(joints[0]).name
        joint = ET.SubElement(robot, "joint", name=joint_name, type=joint_kind)
        ET.SubElement(joint, "parent", link=model.body(parent).name if parent else WORLD_FRAME)
        ET.SubElement(joint, "child", link=child)
        _origin(joint, model.body_pos[b], model.body_quat[b])
        if joint_kind == "revolute":
            j = joints[0]
            ET.SubElement(joint, "axis", xyz=" ".join(f"{v:.9g}" for v in model.jnt_axis[j]))
            low, high = (model.jnt_range[j] if model.jnt_limited[j] else (-math.pi, math.pi))
            limit = model.actuator_forcerange[0] if model.nu else (0.0, 0.0)
            ET.SubElement(joint, "limit", lower=f"{low:.9g}", upper=f"{high:.9g}",
                          effort=f"{max(abs(limit[0]), abs(limit[1])) or 500:.9g}", velocity="100")
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


STEP_TOPICS = ("/state", "/control", "/tf")
"""The log's channels a bag is made of, in the order a step writes them (ties in time keep it)."""

# -- export -------------------------------------------------------------------------------
@dataclass(frozen=True)
class BagSummary:
    """What `export_ros2` wrote: the bag and its message count per topic."""

    path: Path
    counts: dict[str, int]
    duration_s: float


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // _NS_PER_S, "nanosec": t_ns % _NS_PER_S}


def _log_messages(path: Path, topics: tuple[str, ...]) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time ns, decoded JSON) of the log's messages on `topics`, in time order, streamed."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(topics=list(topics), log_time_order=True):
                yield channel.topic, message.log_time, orjson.loads(message.data)
        except (McapError, orjson.JSONDecodeError, ValueError, EOFError) as exc:
            raise LogError(f"{path}: cannot be read message by message ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}); "
                           "the log may be damaged") from None


def _check_output(log: Path, out: Path) -> None:
    if out.suffix != ".mcap":
        raise ConfigError(f"--out {out}: a ROS 2 bag file ends in .mcap")
    if out.exists() and (out.is_dir() or os.path.samefile(out, log)):
        raise ConfigError(f"--out {out}: {'is a folder' if out.is_dir() else 'is the log itself'}; name a new .mcap file")


def export_ros2(log_path: str | os.PathLike, out_path: str | os.PathLike, robot_dir: str | os.PathLike | None = None) -> BagSummary:
    """Write the run log `log_path` as the ROS 2 bag `out_path` (see the module's notes).

    Parameters
    ----------
    log_path
        A run log (`deltasim run`); complete, closed early (a diverged or interrupted run), or
        never closed (a killed run: the steps it holds).
    out_path
        The bag, ending in ``.mcap``; its folder is created if needed, and nothing is written
        outside it (a temporary file there, renamed onto `out_path` when whole).
    robot_dir
        The robot folder the run was made on, if it is not where the log says.

    Raises
    ------
    LogError
        If the log is not a readable run log.
    ConfigError
        If `out_path` is not a new or replaceable ``.mcap`` file.
    """
    from mcap.writer import CompressionType, Writer
    from mcap_ros2._dynamic import serialize_dynamic

    from deltasim.logs.reader import for_each_message, has_summary, list_channels, read_metadata
    from deltasim.outputs import output_folder, publishing
    from deltasim.replay import plant_of_log, read_log
    from deltasim.robot.folder import robot_of_run

    log, out = Path(log_path), Path(out_path)
    if not log.is_file():
        read_log(log)  # a missing path or a folder: the log reader's one-line error
        raise LogError(f"{log}: not a regular file")
    _check_output(log, out)
    channels = list_channels(log)  # not an MCAP file, corrupted: LogError
    for topic in ("/state", "/control"):
        if topic not in channels:
            raise LogError(f"{log}: no {topic} channel; not a deltasim run log")
    metadata = read_metadata(log)
    plant = plant_of_log(metadata, robot_dir, where=str(log))
    model = plant.model
    static = [model.body(b).name for b in range(1, model.nbody) if int(model.body_weldid[b]) == 0]
    moving = [model.body(b).name for b in range(1, model.nbody) if int(model.body_weldid[b]) != 0]
    robot = robot_of_run(metadata, robot_dir, where=str(log))
    description = urdf_of_model(model, robot.path, name=robot.name)
    folder = output_folder(out.parent if str(out.parent) else Path("."), "--out")
    counts = dict.fromkeys(MESSAGE_TYPES, 0)
    last_ns = 0
    with publishing(folder / out.name, "write the bag", mcap_profile=BAG_PROFILE) as temporary, open(temporary, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile=BAG_PROFILE, library="deltasim export-ros2")
        schemas, encoders, ids = {}, {}, {}
        for type_name in sorted(set(MESSAGE_TYPES.values())):
            text = message_definition(type_name)
            schemas[type_name] = writer.register_schema(type_name, "ros2msg", text.encode())
            encoders[type_name] = serialize_dynamic(type_name, text)[type_name]
        for topic, type_name in MESSAGE_TYPES.items():
            ids[topic] = writer.register_channel(topic, "cdr", schemas[type_name],
                                                 metadata={"offered_qos_profiles": _qos_yaml(topic in LATCHED_TOPICS)})

        def write(topic: str, t_ns: int, message: dict) -> None:
            writer.add_message(ids[topic], log_time=t_ns, publish_time=t_ns, sequence=counts[topic],
                               data=encoders[MESSAGE_TYPES[topic]](message))
            counts[topic] += 1

        writer.add_metadata("deltasim", {k: orjson.dumps(v).decode() for k, v in metadata.items()})
        write(DESCRIPTION_TOPIC, 0, {"data": description})
        pending_state: dict[int, dict] = {}
        static_sent = False

        def on_message(topic: str, t_ns: int, document: dict) -> None:
            nonlocal last_ns, static_sent
            last_ns = max(last_ns, t_ns)
            if topic == "/tf":
                transforms = document["transforms"]
                if not static_sent:
                    write(TF_STATIC_TOPIC, t_ns, {"transforms": [_transform(t) for t in transforms if t["child_frame_id"] in static]})
                    static_sent = True
                write(TF_TOPIC, t_ns, {"transforms": [_transform(t) for t in transforms if t["child_frame_id"] in moving]})
            elif topic == "/state":
                pending_state[t_ns] = document
            else:  # /control: the step's state came just before (same time)
                state = pending_state.pop(t_ns, None)
                if state is None:
                    return
                torque = document.get("applied_torque_nm") or document["torque_nm"]  # older logs lack the applied torque
                write(CLOCK_TOPIC, t_ns, {"clock": _stamp(t_ns)})
                write(JOINT_STATES_TOPIC, t_ns, {
                    "header": {"stamp": _stamp(t_ns), "frame_id": ""}, "name": list(SHOULDER_JOINTS),
                    "position": _floats(state["alpha_rad"]), "velocity": _floats(state["alpha_dot_rad_s"]),
                    "effort": [-v for v in _floats(torque)],  # the motors' gear is -1: τ lifts, α points down
                })

        if has_summary(log):  # closed: mcap's reader, in log-time order through the index
            for topic, t_ns, document in _log_messages(log, STEP_TOPICS):
                on_message(topic, t_ns, document)
        else:  # cut short (killed, a full disk): the messages it holds, chunk by chunk
            def decoded(topic: str, t_ns: int, payload: bytes) -> None:
                try:
                    document = orjson.loads(payload)
                except orjson.JSONDecodeError as exc:
                    raise LogError(f"{log}: a {topic} message is not valid JSON: {exc}") from None
                on_message(topic, t_ns, document)

            for_each_message(log, STEP_TOPICS, decoded)

        writer.finish()
    return BagSummary(out, counts, last_ns / _NS_PER_S)


def _floats(values) -> list[float]:
    return [math.nan if v is None else float(v) for v in values]  # the log writes a non-finite number as null


def _transform(t: dict) -> dict:
    """A geometry_msgs/TransformStamped from a foxglove.FrameTransform of the log (same frames, same numbers)."""
    stamp = t["timestamp"]
    return {
        "header": {"stamp": {"sec": stamp["sec"], "nanosec": stamp["nsec"]}, "frame_id": t["parent_frame_id"]},
        "child_frame_id": t["child_frame_id"],
        "transform": {"translation": t["translation"], "rotation": t["rotation"]},
    }
