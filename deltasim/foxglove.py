"""Foxglove-ready channels of a run log: body frames on `/tf`, link geometry and reference path on `/scene`.

Foxglove's 3D panel draws a robot from two of its well-known schemas: ``foxglove.FrameTransforms``
(where each body's frame is) and ``foxglove.SceneUpdate`` (what to draw in each frame). A
`SceneLogger` registers both on a `deltasim.logs.RunLogWriter`, JSON-encoded with the schemas
Foxglove publishes (vendored in ``deltasim/data/foxglove/``), and writes them from the world-frame body
poses the closed loop records (MuJoCo's ``xpos``/``xquat``), so the 3D view shows exactly what
MuJoCo simulated.

Frames: ``world`` is MuJoCo's world (z up, the floor at z = 0); each body of the model (``base``,
``arm1``, ``rod1a`` ... ``rod3b``, ``platform``, and ``payload`` when there is one) is a child of
``world`` named after the body. The link geometry is MuJoCo's own: every visual mesh geom becomes
a triangle list in its body's frame (the compiled model's vertices, so MuJoCo's re-centering of
meshes is accounted for), boxes, cylinders and spheres become the matching primitives. The
reference path is a line strip in ``world``.

References
----------
Foxglove message schemas, https://docs.foxglove.dev/docs/visualization/message-schemas/
(JSON schemas from the npm package ``@foxglove/schemas``, see ``deltasim/data/foxglove/sources.json``).
"""

from __future__ import annotations

import json
import math
from functools import cache

import mujoco
import numpy as np
import orjson

from deltasim.geometry import DeltaGeometry, base_to_world
from deltasim.resources import data_path

__all__ = [
    "FOXGLOVE_SCHEMA_DIR",
    "SCENE_TOPIC",
    "TF_TOPIC",
    "WORLD_FRAME",
    "SceneLogger",
    "body_names",
    "foxglove_schema",
    "frame_transforms_message",
    "link_entities",
    "reference_path_points_m",
    "scene_update_message",
]

TF_TOPIC = "/tf"
SCENE_TOPIC = "/scene"
WORLD_FRAME = "world"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCENE_UPDATE = "foxglove.SceneUpdate"
FOXGLOVE_SCHEMA_DIR = data_path("foxglove")
REFERENCE_PATH_ID = "reference_path"
REFERENCE_PATH_RGBA = (0.1, 0.85, 0.3, 1.0)
REFERENCE_PATH_THICKNESS_M = 0.003
MAX_PATH_POINTS = 1000
"""The reference path is drawn through at most this many planner samples (always with both ends)."""

_VISUAL_GROUP_MAX = 2  # MuJoCo geom groups 0-2 are visible by default; the model's visuals are in 2
_ZERO_DURATION = {"sec": 0, "nsec": 0}  # lifetime 0: the entity stays until replaced


def foxglove_schema(name: str) -> dict:
    """Foxglove's published JSON schema `name` (e.g. ``"foxglove.SceneUpdate"``), from deltasim/data/foxglove
    (a fresh dict each call: callers may change it)."""
    return json.loads(_schema_text(name))


@cache
def _schema_text(name: str) -> str:
    short = name.removeprefix("foxglove.")
    path = FOXGLOVE_SCHEMA_DIR / f"{short}.json"
    try:
        schema = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FileNotFoundError(f"Foxglove schema {name!r} not readable at {path}: {exc}") from None
    if schema.get("title") != name:
        raise ValueError(f"{path} holds schema {schema.get('title')!r}, not {name!r}")
    return json.dumps(schema)


def _stamp(time_s: float) -> dict:
    # Same rounding as the log's integer-nanosecond log_time.
    t_ns = int(time_s * 1_000_000_000 + 0.5)
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _vec(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q_wxyz) -> dict:
    # MuJoCo stores (w, x, y, z); Foxglove names the components.
    return {"x": float(q_wxyz[1]), "y": float(q_wxyz[2]), "z": float(q_wxyz[3]), "w": float(q_wxyz[0])}


def _color(rgba) -> dict:
    return {"r": float(rgba[0]), "g": float(rgba[1]), "b": float(rgba[2]), "a": float(rgba[3])}


def _pose(pos, quat_wxyz) -> dict:
    return {"position": _vec(pos), "orientation": _quat(quat_wxyz)}


def _empty_entity(time_s: float, frame_id: str, entity_id: str, frame_locked: bool) -> dict:
    # Foxglove's JSON schema lists every field of SceneEntity as required.
    return {
        "timestamp": _stamp(time_s), "frame_id": frame_id, "id": entity_id,
        "lifetime": dict(_ZERO_DURATION), "frame_locked": frame_locked, "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
        "triangles": [], "texts": [], "models": [],
    }


def body_names(model: mujoco.MjModel) -> list[str]:
    """Names of the model's bodies except the world, in body-id order (the `/tf` child frames)."""
    return [model.body(i).name for i in range(1, model.nbody)]


def _geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = int(model.geom_matid[g])
    return model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]


def link_entities(model: mujoco.MjModel, time_s: float = 0.0) -> list[dict]:
    """One SceneEntity per body with visual geoms, drawn in the body's frame (frame-locked).

    Mesh geoms become triangle lists (unindexed, so Foxglove shades each face flat), boxes cubes,
    cylinders cylinders, spheres spheres; geoms of other types and geoms on the world body
    (the floor) are left out.
    """
    entities: dict[int, dict] = {}
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if body == 0 or int(model.geom_group[g]) > _VISUAL_GROUP_MAX:
            continue
        kind = int(model.geom_type[g])
        pose = _pose(model.geom_pos[g], model.geom_quat[g])
        color = _color(_geom_rgba(model, g))
        size = model.geom_size[g]
        name = model.body(body).name
        entity = entities.setdefault(body, _empty_entity(time_s, name, name, True))
        entity["metadata"].append({"key": f"geom{g}", "value": model.geom(g).name or f"geom {g}"})
        if kind == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = int(model.geom_dataid[g])
            v0, nv = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
            f0, nf = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
            vertices = model.mesh_vert[v0:v0 + nv]
            faces = model.mesh_face[f0:f0 + nf]
            # 0.01 mm is far below what a screen shows and keeps the message small.
            corners = np.round(vertices[faces.reshape(-1)].astype(float), 5)
            entity["triangles"].append({
                "pose": pose, "points": [{"x": x, "y": y, "z": z} for x, y, z in corners.tolist()],
                "color": color, "colors": [], "indices": [],
            })
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            entity["cubes"].append({"pose": pose, "size": _vec(2 * size), "color": color})
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            entity["cylinders"].append({
                "pose": pose, "size": _vec((2 * size[0], 2 * size[0], 2 * size[1])),
                "bottom_scale": 1.0, "top_scale": 1.0, "color": color,
            })
        elif kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            entity["spheres"].append({"pose": pose, "size": _vec((2 * size[0],) * 3), "color": color})
    return [entities[b] for b in sorted(entities)]


def reference_path_points_m(geometry: DeltaGeometry, reference_position_mm: np.ndarray,
                            max_points: int = MAX_PATH_POINTS) -> np.ndarray:
    """The reference path in MuJoCo's world frame (m), decimated to at most `max_points` rows."""
    ref = np.asarray(reference_position_mm, float).reshape(-1, 3)
    if ref.shape[0] == 0:
        return np.empty((0, 3))
    stride = max(1, math.ceil(ref.shape[0] / max(2, max_points - 1)))
    index = np.arange(0, ref.shape[0], stride)
    if index[-1] != ref.shape[0] - 1:
        index = np.append(index, ref.shape[0] - 1)
    return base_to_world(geometry, ref[index] / 1e3)


def scene_update_message(model: mujoco.MjModel, path_world_m: np.ndarray, time_s: float = 0.0) -> dict:
    """A ``foxglove.SceneUpdate``: the link geometry of every body and the reference path."""
    entities = link_entities(model, time_s)
    path = _empty_entity(time_s, WORLD_FRAME, REFERENCE_PATH_ID, False)
    path["metadata"].append({"key": "what", "value": "planner reference of the platform centre"})
    path["lines"].append({
        "type": 0,  # LINE_STRIP
        "pose": _pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
        "thickness": REFERENCE_PATH_THICKNESS_M, "scale_invariant": False,
        "points": [{"x": x, "y": y, "z": z} for x, y, z in np.asarray(path_world_m, float).tolist()],
        "color": _color(REFERENCE_PATH_RGBA), "colors": [], "indices": [],
    })
    entities.append(path)
    return {"deletions": [], "entities": entities}


def frame_transforms_message(time_s: float, names: list[str], xpos: np.ndarray, xquat: np.ndarray) -> dict:
    """A ``foxglove.FrameTransforms`` placing each body frame `names[i]` in ``world``.

    `xpos` (n, 3) and `xquat` (n, 4, MuJoCo's w-x-y-z order; arrays or nested lists) are the
    poses of those bodies.
    """
    stamp = _stamp(time_s)
    if isinstance(xpos, np.ndarray):
        xpos, xquat = xpos.tolist(), np.asarray(xquat).tolist()
    return {"transforms": [
        {"timestamp": stamp, "parent_frame_id": WORLD_FRAME, "child_frame_id": name,
         "translation": {"x": p[0], "y": p[1], "z": p[2]},
         "rotation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}}
        for name, p, q in zip(names, xpos, xquat)
    ]}


TF_RATE_HZ = 50.0
"""Default rate of `/tf` messages (Hz)."""


class SceneLogger:
    """Writes `/tf` and `/scene` into a run log, block by block, alongside the per-step channels.

    Parameters
    ----------
    writer : deltasim.logs.RunLogWriter
        The open log; the two channels are registered on it here and the scene is written at t = 0.
    model : mujoco.MjModel
        The simulated model (its bodies become frames, its visual geoms the drawn geometry).
    geometry : DeltaGeometry
        Maps the reference path from the paper's base frame to MuJoCo's world.
    reference_position_mm : array (N, 3)
        The planner's platform positions (base frame, mm), drawn as a line strip.
    rate_hz : float, default 50
        Rate of `/tf` messages (the first logged step of each 1/rate_hz interval). 50 Hz is
        smooth in Foxglove and costs 50 messages of ~2 kB per simulated second.
    scene_period_s : float, default 5
        `/scene` is re-sent this often (simulated time), for viewers that join a stream late;
        Foxglove itself keeps the t = 0 message when seeking.
    """

    def __init__(self, writer, model: mujoco.MjModel, geometry: DeltaGeometry, reference_position_mm,
                 rate_hz: float = TF_RATE_HZ, scene_period_s: float = 5.0):
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if not (math.isfinite(scene_period_s) and scene_period_s > 0):
            raise ValueError(f"scene_period_s must be a positive number, got {scene_period_s!r}")
        self._writer = writer
        self._rate_hz = float(rate_hz)
        self._scene_period_s = float(scene_period_s)
        self._names = body_names(model)
        self._nbody = model.nbody
        self._tf_id = writer.add_channel(TF_TOPIC, FRAME_TRANSFORMS, foxglove_schema(FRAME_TRANSFORMS))
        self._scene_id = writer.add_channel(SCENE_TOPIC, SCENE_UPDATE, foxglove_schema(SCENE_UPDATE))
        self._scene = scene_update_message(model, reference_path_points_m(geometry, reference_position_mm), 0.0)
        self._last_tick = -1  # index of the last 1/rate_hz interval that got a /tf message
        self._last_scene_tick = 0
        self._write_scene(0.0)

    @property
    def rate_hz(self) -> float:
        return self._rate_hz

    def _write_scene(self, time_s: float) -> None:
        stamp = _stamp(time_s)
        for entity in self._scene["entities"]:
            entity["timestamp"] = stamp
        self._writer.write_message(self._scene_id, time_s, orjson.dumps(self._scene))

    def write_block(self, t_s: np.ndarray, body_xpos: np.ndarray, body_xquat: np.ndarray) -> int:
        """Write the `/tf` (and any due `/scene`) messages of a block of logged steps; returns the `/tf` count.

        `t_s` (m,), `body_xpos` (m, nbody, 3) and `body_xquat` (m, nbody, 4) are consecutive
        steps in time order, world body included (row 0, skipped). Steps whose poses are not
        finite are skipped (Foxglove's schema has no NaN).
        """
        t_s = np.asarray(t_s, float)
        if t_s.size == 0:
            return 0
        if body_xpos.shape != (t_s.size, self._nbody, 3) or body_xquat.shape != (t_s.size, self._nbody, 4):
            raise ValueError(f"write_block: expected poses of shape ({t_s.size}, {self._nbody}, 3|4), "
                             f"got {body_xpos.shape} and {body_xquat.shape}")
        # Interval index of every step (1e-9 guards against t*rate landing just below an integer).
        ticks = np.floor(t_s * self._rate_hz + 1e-9).astype(np.int64)
        first = np.flatnonzero(np.diff(ticks, prepend=self._last_tick) > 0)
        xpos, xquat = body_xpos[first, 1:], body_xquat[first, 1:]
        finite = np.isfinite(xpos).all(axis=(1, 2)) & np.isfinite(xquat).all(axis=(1, 2))
        write, tf_id, names, dumps = self._writer.write_message, self._tf_id, self._names, orjson.dumps
        written = 0
        # One tolist() per block: the per-message work is then plain Python lists.
        for time_s, ok, p, q in zip(t_s[first].tolist(), finite.tolist(), xpos.tolist(), xquat.tolist()):
            if ok:
                write(tf_id, time_s, dumps(frame_transforms_message(time_s, names, p, q)))
                written += 1
        self._last_tick = max(self._last_tick, int(ticks[-1]))
        scene_tick = int(math.floor(float(t_s[-1]) / self._scene_period_s + 1e-9))
        if scene_tick > self._last_scene_tick:
            self._last_scene_tick = scene_tick
            self._write_scene(scene_tick * self._scene_period_s)
        return written
