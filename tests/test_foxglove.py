"""Foxglove channels: valid against Foxglove's published schemas, consistent with MuJoCo, durable.

Ground truth: Foxglove's own JSON schemas (vendored from the npm package @foxglove/schemas) and
the MuJoCo model itself (body and geom poses from mj_forward).
"""

import json
import os
import signal
import subprocess
import sys

import jsonschema
import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader

from deltasim.errors import DivergenceError
from deltasim.foxglove import (
    FOXGLOVE_SCHEMA_DIR,
    SCENE_TOPIC,
    TF_TOPIC,
    SceneLogger,
    body_names,
    foxglove_schema,
    frame_transforms_message,
    reference_path_points_m,
    scene_update_message,
)
from deltasim.geometry import base_to_world
from deltasim.logs import RunLogWriter, read_channel, read_run
from deltasim.plant import DeltaPlant
from deltasim.scenarios import compose
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec

# ~1 s: 60 mm sideways and 40 mm down from home
SHORT = TrajectorySpec(name="short", waypoints_m=((0.0, 0.0, 0.36), (0.06, 0.0, 0.40)))
RATE_HZ = 50.0


def _validator(name):
    schema = foxglove_schema(name)
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("fox") / "short.mcap"
    result = simulate(RunConfig(SHORT), log_path=path)
    return path, result


@pytest.fixture(scope="module")
def plant():
    return DeltaPlant()


def test_vendored_schemas_are_foxglove_s():
    # the names Foxglove recognises, and the fields its docs list as required
    tf = foxglove_schema("foxglove.FrameTransforms")
    assert tf["title"] == "foxglove.FrameTransforms" and tf["required"] == ["transforms"]
    item = tf["properties"]["transforms"]["items"]
    assert set(item["required"]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert item["properties"]["rotation"]["required"] == ["x", "y", "z", "w"]
    scene = foxglove_schema("foxglove.SceneUpdate")
    assert scene["title"] == "foxglove.SceneUpdate" and set(scene["required"]) == {"deletions", "entities"}
    entity = scene["properties"]["entities"]["items"]
    assert {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "triangles", "lines"} <= set(entity["required"])
    sources = json.loads((FOXGLOVE_SCHEMA_DIR / "sources.json").read_text())
    assert sources["package"] == "@foxglove/schemas" and "FrameTransforms.json" in sources["files"]


def test_log_channels_use_foxglove_names_and_schemas(short_run):
    path, _ = short_run
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {ch.topic: (ch, summary.schemas[ch.schema_id]) for ch in summary.channels.values()}
    for topic, name in ((TF_TOPIC, "foxglove.FrameTransforms"), (SCENE_TOPIC, "foxglove.SceneUpdate")):
        channel, schema = by_topic[topic]
        assert channel.message_encoding == "json"
        assert schema.name == name and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == foxglove_schema(name)  # exactly Foxglove's schema


def test_every_message_is_valid_against_foxglove_s_schema(short_run):
    path, _ = short_run
    for topic, name in ((TF_TOPIC, "foxglove.FrameTransforms"), (SCENE_TOPIC, "foxglove.SceneUpdate")):
        validator = _validator(name)
        _, payloads = read_channel(path, topic)
        assert payloads
        for payload in payloads:
            validator.validate(payload)


def test_invalid_message_is_rejected_by_the_vendored_schema(plant):
    # the validation above can fail: a transform without its rotation, or a w-less quaternion
    validator = _validator("foxglove.FrameTransforms")
    message = frame_transforms_message(0.0, body_names(plant.model), plant.data.xpos[1:], plant.data.xquat[1:])
    del message["transforms"][0]["rotation"]["w"]
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(message)


def test_tf_holds_mujoco_s_body_poses_at_rate(short_run):
    path, result = short_run
    times, payloads = read_channel(path, TF_TOPIC)
    t_s = result.series["time_s"]
    # one message per 1/rate interval, at its first control step: t = 0, 0.02, 0.04, ...
    expected_steps = np.flatnonzero(np.diff(np.floor(t_s * RATE_HZ + 1e-9), prepend=-1) > 0)
    assert len(payloads) == len(expected_steps) == int(np.ceil(len(t_s) / 1000 * RATE_HZ - 1e-9))
    np.testing.assert_allclose(times, t_s[expected_steps], atol=1e-9)
    names = body_names(DeltaPlant().model)
    xpos, xquat, every = result.body_poses.xpos_m, result.body_poses.xquat, result.body_poses.every_steps
    for k, payload in zip(expected_steps, payloads):
        transforms = payload["transforms"]
        assert [tr["child_frame_id"] for tr in transforms] == names
        assert all(tr["parent_frame_id"] == "world" for tr in transforms)
        got_p = np.array([[tr["translation"][a] for a in "xyz"] for tr in transforms])
        got_q = np.array([[tr["rotation"][a] for a in "wxyz"] for tr in transforms])
        assert np.array_equal(got_p, xpos[k // every, 1:]) and np.array_equal(got_q, xquat[k // every, 1:])  # exact: floats round-trip
        stamp = transforms[0]["timestamp"]
        assert stamp["sec"] * 10**9 + stamp["nsec"] == int(round(t_s[k] * 1e9))


def _pose_matrix(pose):
    q = np.array([pose["orientation"][a] for a in "wxyz"])
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, q)
    return np.array([pose["position"][a] for a in "xyz"]), mat.reshape(3, 3)


def test_scene_geometry_lands_where_mujoco_draws_it(plant):
    # Compose Foxglove's chain (world <- body from /tf, body <- primitive pose) for every mesh
    # vertex and compare with MuJoCo's own world-frame geom pose applied to the same vertex.
    model, data = plant.model, plant.data
    plant.reset(np.array([0.08, -0.05, 0.45]))  # arms and rods away from any symmetric pose
    names = body_names(model)
    tf = {tr["child_frame_id"]: tr for tr in frame_transforms_message(0.0, names, data.xpos[1:], data.xquat[1:])["transforms"]}
    scene = scene_update_message(model, np.zeros((2, 3)))
    checked = 0
    for entity in scene["entities"]:
        if entity["frame_id"] == "world":
            continue
        assert entity["frame_locked"] is True and entity["id"] == entity["frame_id"]
        body = model.body(entity["frame_id"]).id
        tr = tf[entity["frame_id"]]
        body_p, body_r = _pose_matrix({"position": tr["translation"], "orientation": tr["rotation"]})
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
        assert len(geoms) == len(entity["triangles"])
        for g, triangles in zip(geoms, entity["triangles"]):
            local_p, local_r = _pose_matrix(triangles["pose"])
            points = np.array([[p[a] for a in "xyz"] for p in triangles["points"]])
            world = (body_r @ (local_r @ points.T + local_p[:, None]) + body_p[:, None]).T
            mesh = model.geom_dataid[g]
            faces = model.mesh_face[model.mesh_faceadr[mesh]:model.mesh_faceadr[mesh] + model.mesh_facenum[mesh]]
            vertices = model.mesh_vert[model.mesh_vertadr[mesh]:][faces.reshape(-1)]
            truth = (data.geom_xmat[g].reshape(3, 3) @ vertices.T).T + data.geom_xpos[g]
            np.testing.assert_allclose(world, truth, atol=2e-5)  # points are rounded to 0.01 mm
            checked += 1
    assert checked == 11  # base, 3 arms, 6 rods, platform


def test_reference_path_is_drawn_in_the_world_frame(short_run, plant):
    path, result = short_run
    _, scenes = read_channel(path, SCENE_TOPIC)
    entity = next(e for e in scenes[0]["entities"] if e["id"] == "reference_path")
    assert entity["frame_id"] == "world" and entity["lines"][0]["type"] == 0  # LINE_STRIP
    points = np.array([[p[a] for a in "xyz"] for p in entity["lines"][0]["points"]])
    ref_mm = result.series["reference_position_mm"]
    np.testing.assert_allclose(points[0], base_to_world(plant.geometry, ref_mm[0] / 1e3), atol=1e-12)
    np.testing.assert_allclose(points[-1], base_to_world(plant.geometry, ref_mm[-1] / 1e3), atol=1e-12)
    # MuJoCo's platform body starts on the path's first point (the plant is reset there)
    platform = plant.model.body("platform").id
    np.testing.assert_allclose(result.body_poses.xpos_m[0, platform], points[0], atol=1e-6)


def test_scene_round_trip_and_decimated_path(short_run, plant):
    path, result = short_run
    times, scenes = read_channel(path, SCENE_TOPIC)
    assert times.tolist() == [0.0]  # a 1 s run: only the t = 0 scene (re-sent every 5 s)
    ref = reference_path_points_m(plant.geometry, result.series["reference_position_mm"])
    assert scenes[0] == json.loads(json.dumps(scene_update_message(plant.model, ref, 0.0)))
    long = reference_path_points_m(plant.geometry, np.zeros((18_231, 3)), max_points=1000)
    assert 2 <= len(long) <= 1000


def test_blocks_of_any_size_give_the_same_messages(tmp_path, plant):
    # /tf decimation must not depend on where the loop cuts its blocks
    n = 1234
    t_s = np.arange(n) * 1e-3
    rng = np.random.default_rng(3)
    xpos = rng.normal(size=(n, plant.model.nbody, 3))
    xquat = rng.normal(size=(n, plant.model.nbody, 4))
    logs = []
    for sizes in ((100,), (37, 1, 250)):
        path = tmp_path / f"blocks_{len(sizes)}.mcap"
        writer = RunLogWriter(path, {})
        scene = SceneLogger(writer, plant.model, plant.geometry, np.full((n, 3), 360.0), scene_period_s=0.5)
        start, i = 0, 0
        while start < n:
            stop = min(n, start + sizes[i % len(sizes)])
            scene.write_block(t_s[start:stop], xpos[start:stop], xquat[start:stop])
            start, i = stop, i + 1
        writer.close()
        logs.append((read_channel(path, TF_TOPIC), read_channel(path, SCENE_TOPIC)[0]))
    (tf_a, scene_a), (tf_b, scene_b) = logs
    assert np.array_equal(tf_a[0], tf_b[0]) and tf_a[1] == tf_b[1]
    assert len(tf_a[1]) == 62  # ceil(1.234 s * 50 Hz)
    assert scene_a.tolist() == scene_b.tolist() == [0.0, 0.5, 1.0]


def test_non_finite_poses_are_skipped(tmp_path, plant):
    writer = RunLogWriter(tmp_path / "nan.mcap", {})
    scene = SceneLogger(writer, plant.model, plant.geometry, np.full((2, 3), 360.0))
    xpos = np.zeros((40, plant.model.nbody, 3))
    xquat = np.tile([1.0, 0, 0, 0], (40, plant.model.nbody, 1))
    xpos[20, 3, 0] = np.nan  # the second 20 ms interval starts on a NaN
    assert scene.write_block(np.arange(40) * 1e-3, xpos, xquat) == 1
    writer.close()


def test_log_cut_at_any_byte_keeps_the_scene_messages_before_the_cut(tmp_path, short_run):
    path, _ = short_run
    data = path.read_bytes()
    full_tf = read_channel(path, TF_TOPIC)[1]
    rng = np.random.default_rng(6)
    cuts = sorted(rng.integers(len(data) // 20, len(data) - 1, size=6).tolist())
    counts = []
    for cut in cuts:
        cut_path = tmp_path / f"cut_{cut}.mcap"
        cut_path.write_bytes(data[:cut])
        run = read_run(cut_path)
        assert not run.complete and "truncated at byte" in run.reason
        times, tf = read_channel(cut_path, TF_TOPIC)
        assert tf == full_tf[:len(tf)]  # a prefix, in order
        assert len(read_channel(cut_path, SCENE_TOPIC)[1]) == 1  # the t = 0 scene is always there
        if len(run):
            assert times.size == 0 or times[-1] <= run.time_s[-1] + 0.1  # written block by block
        counts.append(len(tf))
    assert counts == sorted(counts) and counts[-1] > counts[0]


KILLED_RUN = """
import os, signal
from deltasim.simulate import RunConfig, simulate
from deltasim.trajectory import TrajectorySpec

spec = TrajectorySpec(name="short", waypoints_m=((0.0, 0.0, 0.36), (0.06, 0.0, 0.40)))

def progress(fraction):
    if fraction >= 0.6:  # the block ending at step 600 of 988 has just been logged
        os.kill(os.getpid(), signal.SIGKILL)

simulate(RunConfig(spec), log_path={path!r}, progress=progress)
"""


def test_run_killed_mid_way_keeps_all_but_the_last_quarter_second(tmp_path):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(__file__)), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", KILLED_RUN.format(path=str(path))], capture_output=True, timeout=120, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert not path.exists()
    path = tmp_path / "killed.partial.mcap"  # the log's name until its run completes
    run = read_run(path)
    assert not run.complete and "never closed" in run.reason
    killed_at = 0.600  # s: 600 steps logged when the process died (progress after each block)
    assert killed_at - 0.25 - 1e-9 <= run.time_s[-1] < killed_at
    assert run.metadata["run"] == "short_fopid"
    times, tf = read_channel(path, TF_TOPIC)
    assert len(read_channel(path, SCENE_TOPIC)[1]) == 1
    assert len(tf) > 0 and times[-1] >= killed_at - 0.25 - 0.1


def test_diverged_run_log_says_incomplete_and_why(tmp_path):
    path = tmp_path / "boom.mcap"
    scenario = compose("disturbance").with_parameters(disturbance={"start_s": 0.5, "amplitude_nm": 1e9})
    with pytest.raises(DivergenceError) as info:
        simulate(RunConfig(SHORT, "iopid", scenario=scenario), log_path=path)
    assert not path.exists()
    path = tmp_path / "boom.partial.mcap"
    run = read_run(path)
    assert not run.complete and str(info.value) in run.reason
    times, tf = read_channel(path, TF_TOPIC)
    validator = _validator("foxglove.FrameTransforms")
    for payload in tf:
        validator.validate(payload)  # no NaN reached /tf
    assert times[-1] <= run.time_s[-1]  # nothing after the last good step
