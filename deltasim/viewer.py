"""MuJoCo's interactive viewer on a run, live (`RunViewer`, ``deltasim run --view``) or from its
log (`deltasim.replay.view`, ``deltasim replay --view``).

Both use ``mujoco.viewer.launch_passive``: the window is MuJoCo's own (mouse to orbit, pan and
zoom; double-click to select a body), drawn on its own thread, while this process decides what
it shows. A run's viewer shows a copy of the plant's state, taken after every block of control
steps (the loop is not slowed between blocks, and a body the user drags in the window moves the
copy only: the run and its log are untouched).

`require_display` checks before any window is opened that there is a display GLFW can open, so a
machine without one gets a one-line `ConfigError` (exit 2 from the command line) instead of
GLFW's warnings and MuJoCo's ``MUJOCO_LOG.TXT`` in the current folder.
"""

from __future__ import annotations

import os
import threading
from contextlib import contextmanager
from typing import Any

import mujoco

from deltasim.errors import ConfigError

__all__ = ["RunViewer", "default_camera", "has_display", "open_viewer", "require_display"]

CLOSE_WAIT_S = 5.0
"""How long closing waits for the viewer's thread to let go of its window and GL context."""


def has_display() -> bool:
    """True when an X11 or Wayland display is named (``DISPLAY`` / ``WAYLAND_DISPLAY``)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def require_display(alternative: str = "") -> None:
    """Raise `ConfigError` (one line) unless GLFW can open the named display.

    `alternative` is appended to the message (what to do instead, e.g. "render offscreen with
    --video out.mp4")."""
    tail = f"; {alternative}" if alternative else ""
    if not has_display():
        raise ConfigError(f"no display (DISPLAY is not set) for the MuJoCo viewer{tail}")
    try:
        import glfw
    except Exception as exc:  # the package or its shared library is missing
        raise ConfigError(f"the MuJoCo viewer needs GLFW, which cannot be loaded ({exc}){tail}") from None
    reporting = glfw.ERROR_REPORTING
    glfw.ERROR_REPORTING = "ignore"  # its warnings would be the noise this check is here to avoid
    try:
        opened = glfw.init()
        if opened:
            glfw.terminate()  # the viewer's thread initialises GLFW itself
    finally:
        glfw.ERROR_REPORTING = reporting
    if not opened:
        name = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        raise ConfigError(f"cannot open display {name!r} for the MuJoCo viewer{tail}")


def default_camera(plant) -> mujoco.MjvCamera:
    """The camera deltasim's views share (viewer and video): the whole robot from the front-right, slightly above."""
    from deltasim.geometry import base_to_world
    from deltasim.kinematics import home_position_m

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    # Look between the base and a little below home, from the front-right, slightly above.
    home_world = base_to_world(plant.geometry, home_position_m())
    cam.lookat[:] = (0.0, 0.0, 0.5 * (home_world[2] + plant.geometry.base_height_m) - 0.05)
    cam.distance = 1.2
    cam.azimuth = 135.0
    cam.elevation = -15.0
    return cam


@contextmanager
def open_viewer(model: mujoco.MjModel, data: mujoco.MjData, camera: mujoco.MjvCamera | None = None):
    """MuJoCo's passive viewer on `model` / `data` (the caller calls ``sync()``), closed on leaving.

    Leaving waits (up to `CLOSE_WAIT_S`) for the viewer's thread to end: a process that exits
    while that thread still tears down its GL context can crash. Call `require_display` first.
    """
    import mujoco.viewer

    before = set(threading.enumerate())
    handle = mujoco.viewer.launch_passive(model, data, show_left_ui=False, show_right_ui=False)
    threads = [t for t in threading.enumerate() if t not in before]
    try:
        if camera is not None:
            with handle.lock():
                for name in ("type", "distance", "azimuth", "elevation"):
                    setattr(handle.cam, name, getattr(camera, name))
                handle.cam.lookat[:] = camera.lookat
        yield handle
    finally:
        handle.close()
        for thread in threads:
            thread.join(CLOSE_WAIT_S)


class RunViewer:
    """The viewer of a running simulation: a progress callback (`deltasim.simulate.simulate`) that
    shows the plant's state after every block of control steps.

    The window opens at the first block (after the run's log has forked its writer: a process
    with the viewer's thread does not fork) and closes with `close` (at the end of the run, or
    when the run stops). Closing the window does not stop the run.

    Parameters
    ----------
    plant : deltasim.plant.DeltaPlant
        The plant the run steps; the viewer shows a copy of its ``data``.
    """

    def __init__(self, plant) -> None:
        self.plant = plant
        self._data = mujoco.MjData(plant.model)
        self._context: Any = None
        self._handle: Any = None
        self.frames = 0
        """Blocks shown so far."""

    def __call__(self, fraction: float) -> None:
        if self._handle is None:
            if self._context is not None:  # opened once, then closed: stays closed
                return
            self._copy()
            self._context = open_viewer(self.plant.model, self._data, default_camera(self.plant))
            self._handle = self._context.__enter__()
        if not self._handle.is_running():  # the user closed the window; the run goes on
            return
        with self._handle.lock():
            self._copy()
        self._handle.sync()
        self.frames += 1

    def _copy(self) -> None:
        mujoco.mj_copyData(self._data, self.plant.model, self.plant.data)

    def close(self) -> None:
        """Close the window (idempotent)."""
        if self._context is not None and self._handle is not None:
            handle, self._handle = self._handle, None
            self._context.__exit__(None, None, None)
            del handle

    def __enter__(self) -> RunViewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
