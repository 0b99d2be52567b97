"""Simulated camera: offscreen MuJoCo rendering of the lab scene, on the session clock.

Renders the UR5 scene of :mod:`errloop.sims.arm.ur5_model` (table, grid, red end-effector
marker; task space and cells from the device settings) from its ``scene`` camera at a
fixed frame rate. The arm follows a manipulator (the session's arm from the device
context, or :meth:`SimCamera.follow`): its joint angles when it reports them, otherwise inverse
kinematics of its tool position. Each frame is stamped with the session time at which the
arm pose was sampled (the "exposure"); rendering happens after, as a camera's readout does.
Needs an offscreen GL: ``MUJOCO_GL=egl`` (default here) or ``osmesa``; no GPU required.

``sim://?width=640&height=480&fps=15&camera=scene&shadows=0&antialias=0&queue=4``

:meth:`SimCamera.overlay_homography` gives the cell -> pixel map for the GUI overlay from
the known cell positions, projected through the same camera.
"""

from __future__ import annotations

import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Self

import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.overlay import Homography
from errloop.core.robot.task_space import TaskSpace, TaskSpaceError
from errloop.devices.base import Camera, DeviceContext, DeviceError, Frame, Manipulator
from errloop.devices.capabilities import MapsCells
from errloop.devices.url import DeviceURL

__all__ = ["SimCamera", "marker_colour"]

#: The marker below the flange, along the tool axis (m), and its radius (m).
MARKER_OFFSET_M = 0.05
MARKER_RADIUS_M = 0.018
#: Shadows and reflections make software rendering ~4x slower; off unless asked for.
_EXPENSIVE_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX")


def _kinematics(model: Any, data: Any) -> None:
    """Body, geom and camera poses for ``data.qpos`` (no dynamics: enough to render)."""
    import mujoco

    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_camlight(model, data)


def marker_colour() -> tuple[int, int, int]:
    """The end-effector marker's base colour (RGB 0-255) as modelled in the scene."""
    return (230, 13, 13)


class SimCamera(Camera):
    scheme = "sim"
    summary = "MuJoCo render of the UR5 scene (sim://?width=640&height=480&fps=15)"

    def __init__(
        self,
        context: DeviceContext,
        size: tuple[int, int] = (640, 480),
        fps: float = 15.0,
        camera: str = "scene",
        space: TaskSpace | None = None,
        cells: Iterable[Cell] | None = None,
        shadows: bool = False,
        antialias: bool = False,
        queue: int = 4,
        name: str = "sim-camera",
    ) -> None:
        super().__init__(context, name)
        if not (16 <= size[0] <= 1920 and 16 <= size[1] <= 1080):
            raise ValueError(f"camera size {size}: expected 16..1920 x 16..1080 pixels")
        if not 0 < fps <= 120:
            raise ValueError(f"camera fps {fps}: expected 0-120")
        if queue < 1:
            raise ValueError("queue must be >= 1")
        from errloop.sims.arm.ur5_model import load_model

        self.size, self.fps, self.camera_name, self.shadows = size, float(fps), camera, shadows
        self.space = space or context.settings.space
        self.cells = tuple(cells) if cells is not None else context.settings.cells
        self.model = load_model(self.space.kinematics, self.space, self.cells)
        self._tune_model(antialias)
        try:
            self._camera_id = self.model.camera(camera).id
        except KeyError:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise ValueError(f"no camera {camera!r} in the scene (cameras: {names})") from None
        from errloop.sims.arm.ur5_model import JOINT_NAMES

        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._marker = self.model.geom("ee_marker").id
        self._pose_source: Callable[[], np.ndarray] = self._home_pose
        if context.arm is not None:
            self.follow(context.arm)
        self._frames: deque[Frame] = deque(maxlen=queue)
        self._lock = threading.Lock()
        self._available = context.clock.new_event()
        self._stop = context.clock.new_event()
        self._task: Any = None
        self.dropped = 0  # frames a slow reader lost (oldest first)
        self.skipped = 0  # frame times the renderer was too slow for
        self._ik_cache: tuple[tuple[float, ...], np.ndarray] | None = None

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"width", "height", "fps", "camera", "shadows", "antialias", "queue"})
        width, height = url.param("width", int, 640), url.param("height", int, 480)
        fps = url.param("fps", float, 15.0)
        queue = url.param("queue", int, 4)
        try:
            return cls(
                context,
                (width, height),
                fps,
                url.param("camera", str, "scene"),
                shadows=url.param("shadows", bool, False),
                antialias=url.param("antialias", bool, False),
                queue=queue,
            )
        except ValueError as exc:
            raise url.error(str(exc)) from None

    def _tune_model(self, antialias: bool) -> None:
        """This camera's copy of the scene: software-rendering budget and a visible marker.

        Multisampling, an oversized offscreen buffer and finely tessellated capsules cost
        most of the frame time on a CPU renderer; the lights are dimmed so the table is not
        burnt out; the marker moves from the flange to a point below it on the tool axis, so
        the scene camera sees it as the one distinguishable point.
        """
        vis = self.model.vis
        vis.quality.offsamples = 4 if antialias else 0
        vis.quality.numslices, vis.quality.numstacks = 12, 8  # coarser capsules: 1.5-2x faster
        vis.global_.offwidth, vis.global_.offheight = self.size
        vis.headlight.diffuse[:] = 0.25
        vis.headlight.ambient[:] = 0.15
        self.model.light_diffuse[:] *= 0.6  # the table stays below white
        marker = self.model.geom("ee_marker").id
        self.model.geom_pos[marker] = (0.0, 0.0, MARKER_OFFSET_M)
        if hasattr(self.model, "geom_sameframe"):  # the compiler's "at the body frame" shortcut
            self.model.geom_sameframe[marker] = 0
        self.model.geom_size[marker][0] = MARKER_RADIUS_M

    # ------------------------------------------------------------------ the arm pose

    def _home_pose(self) -> np.ndarray:
        return self.space.joints_for_cell((0, 0))

    def follow(self, manipulator: Manipulator | Callable[[], Sequence[float]]) -> None:
        """Draw the arm where ``manipulator`` is (or where a joint-angle callable says)."""
        if isinstance(manipulator, Manipulator):
            self._pose_source = lambda: self._joints_of(manipulator)
        else:
            self._pose_source = lambda: np.asarray(manipulator(), dtype=float)

    def _joints_of(self, manipulator: Manipulator) -> np.ndarray:
        state = manipulator.state()
        if len(state.joint_positions) == len(self._qadr):
            return np.asarray(state.joint_positions, dtype=float)
        key = tuple(round(v, 6) for v in state.tool_position)
        if self._ik_cache is None or self._ik_cache[0] != key:
            self._ik_cache = (key, self.space.joints_for_position(state.tool_position))
        return self._ik_cache[1]

    def cell_positions(
        self, manipulator: Manipulator | None, cells: Iterable[Cell]
    ) -> dict[Cell, np.ndarray]:
        """Where the tool is at each cell: the manipulator's own map, else the task space."""
        own = manipulator if isinstance(manipulator, MapsCells) else self.space
        return {c: np.asarray(own.cell_position(c), dtype=float) for c in cells}

    # ------------------------------------------------------------------ projection

    def project(self, data: Any, points: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) of world points (n, 3) in this camera, for ``data``'s kinematics.

        Pixel coordinates have (0, 0) at the image's top-left corner; pixel centres are at
        .5, the convention of :mod:`errloop.core.robot.overlay` and the browser canvas.
        """
        w, h = self.size
        pos = data.cam_xpos[self._camera_id]
        rot = data.cam_xmat[self._camera_id].reshape(3, 3)
        local = (np.asarray(points, dtype=float).reshape(-1, 3) - pos) @ rot
        f = 0.5 * h / np.tan(np.radians(self.model.cam_fovy[self._camera_id]) / 2)
        depth = -local[:, 2]
        if np.any(depth <= 0):
            raise ValueError("a point is behind the camera")
        return np.c_[w / 2 + f * local[:, 0] / depth, h / 2 - f * local[:, 1] / depth]

    def marker_pixel(self, joints: Sequence[float]) -> tuple[float, float]:
        """Where the end-effector marker appears for these joint angles."""
        import mujoco

        data = mujoco.MjData(self.model)
        data.qpos[self._qadr] = np.asarray(joints, dtype=float)
        _kinematics(self.model, data)
        u, v = self.project(data, data.geom_xpos[self._marker][None, :])[0]
        return float(u), float(v)

    def overlay_homography(
        self, manipulator: Manipulator | None = None, cells: Iterable[Cell] | None = None
    ) -> Homography:
        """Cell -> pixel map from the marker's projected position at each known cell."""
        cells = list(cells if cells is not None else self.cells)
        positions = self.cell_positions(manipulator, cells)
        pixels = []
        for cell in cells:
            try:
                q = self.space.joints_for_position(positions[cell])
            except TaskSpaceError as exc:
                raise DeviceError(f"{self.name}: cannot place the arm at {cell}: {exc}") from exc
            pixels.append(self.marker_pixel(q))
        return Homography.fit(cells, pixels, self.size)

    # ------------------------------------------------------------------- lifecycle

    @property
    def resolution(self) -> tuple[int, int]:
        return self.size

    @property
    def frame_rate(self) -> float:
        return self.fps

    def _open(self, timeout: float) -> None:
        self._stop.clear()
        started = threading.Event()
        failure: list[BaseException] = []
        clock = self.context.clock
        self._task = clock.spawn(lambda: self._render_loop(started, failure), self.name)
        if not clock.wait(self._available, timeout) and not failure:
            self._stop.set()
            raise DeviceError(f"{self.name}: no frame rendered within {timeout} s")
        if failure:
            clock.join(self._task, timeout)  # re-raises the renderer's failure
            raise DeviceError(f"{self.name}: renderer failed: {failure[0]}")

    def _close(self) -> None:
        self._stop.set()
        if self._task is not None:
            task, self._task = self._task, None
            self.context.clock.join(task, 10.0)

    def _render_loop(self, started: threading.Event, failure: list[BaseException]) -> None:
        import mujoco

        clock = self.context.clock
        try:
            renderer = mujoco.Renderer(self.model, self.size[1], self.size[0])
        except Exception as exc:
            failure.append(exc)
            self._available.set()
            raise DeviceError(
                f"{self.name}: offscreen rendering unavailable with MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL', '(unset)')} ({exc}); set MUJOCO_GL=egl or osmesa "
                "before mujoco is first imported and install libegl1 / libosmesa6"
            ) from exc
        data = mujoco.MjData(self.model)
        option = mujoco.MjvOption()
        period, t0, k, index = 1.0 / self.fps, clock.now(), 0, 0
        started.set()
        try:
            while True:
                due = t0 + k * period
                if clock.wait(self._stop, max(0.0, due - clock.now())):
                    return
                now = clock.now()
                behind = int((now - due) // period)
                if behind > 0:  # too slow for the frame rate: skip, do not pile up
                    self.skipped += behind
                    k += behind
                t_exposure = clock.now()
                data.qpos[self._qadr] = self._pose_source()
                _kinematics(self.model, data)
                renderer.update_scene(data, self._camera_id, option)
                if not self.shadows:
                    for flag in _EXPENSIVE_FLAGS:
                        renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
                image = renderer.render().copy()
                frame = Frame(
                    image=image, t=t_exposure, index=index, meta={"camera": self.camera_name}
                )
                with self._lock:
                    if len(self._frames) == self._frames.maxlen:
                        self.dropped += 1
                    self._frames.append(frame)
                    self._available.set()
                index += 1
                k += 1
        finally:
            renderer.close()

    def read(self, timeout: float) -> Frame:
        """The oldest undelivered frame; ``meta["dropped"]`` counts frames a slow reader lost."""
        self._require_open()
        task = self._task
        if not self.context.clock.wait(self._available, timeout):
            if task is not None and task.done:
                self.context.clock.join(task, 1.0)
            raise TimeoutError(f"{self.name}: no frame within {timeout} s")
        with self._lock:
            if not self._frames:
                raise TimeoutError(f"{self.name}: no frame within {timeout} s")
            frame = self._frames.popleft()
            if not self._frames:
                self._available.clear()
        return Frame(
            frame.image,
            frame.t,
            frame.index,
            {**frame.meta, "dropped": self.dropped, "skipped": self.skipped},
        )
