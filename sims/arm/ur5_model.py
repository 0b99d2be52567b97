"""MuJoCo scene of the lab: a UR5 built from its DH parameters on a table with the grid drawn.

Each link is a body whose frame is the DH frame before its joint, so MuJoCo's joint angles
*are* the controller's joint angles and :mod:`errloop.core.robot.ur5_kinematics` computes the same
tool pose as the simulator. Links are simple capsules; joints are position-servoed with
gravity compensated (as the UR's controller does). Names other code relies on:

* joints and actuators: :data:`JOINT_NAMES`
* site ``tool`` at the flange; geom ``ee_marker``: the red end-effector marker the person sees
* geom ``table`` (top at z = 0, the robot's base plane); geoms ``cell_<x>_<y>`` (grid tiles)
  and ``edge_<i>`` (lines between neighbouring cells), drawn on the table under the tool
* cameras ``scene`` (the person's view, from the front) and ``top`` (plan view)

``MENAGERIE_ROOT`` may point at a local MuJoCo Menagerie checkout; :func:`menagerie_ur5e_xml`
finds its UR5e there (nothing is downloaded) and :func:`load_menagerie_model` puts it in the
same scene, calibrated onto the UR5e DH kinematics.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from errloop.core.learning.grids import Cell
from errloop.core.robot.task_space import TaskSpace
from errloop.core.robot.ur5_kinematics import UR5, DHParameters
from errloop.core.runtime.errors import ConfigError

__all__ = [
    "JOINT_NAMES",
    "MENAGERIE_JOINTS",
    "MenagerieError",
    "build_mjcf",
    "load_menagerie_model",
    "load_model",
    "menagerie_ur5e_xml",
]

JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
#: Joint names of the Menagerie UR5e, attached under the prefix ``arm/``.
MENAGERIE_JOINTS = tuple(f"arm/{name}_joint" for name in JOINT_NAMES)
#: Largest disagreement (m or rad) allowed between the Menagerie model and the UR5e DH table.
MENAGERIE_TOLERANCE = 0.01
_LINK_RADIUS = (0.06, 0.05, 0.04, 0.035, 0.035, 0.035)
#: Servo stiffness (N m / rad) and damping (N m s / rad) per joint: stiff enough that the
#: tool lags a 1 s move by well under a millimetre.
_KP = (20000.0, 20000.0, 10000.0, 3000.0, 3000.0, 3000.0)
_KV = (1000.0, 1000.0, 500.0, 100.0, 100.0, 100.0)


class MenagerieError(ConfigError, FileNotFoundError):
    """``MENAGERIE_ROOT`` is set but does not hold the expected model."""


def _v(values: Iterable[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in values)


def _quat_x(angle: float) -> tuple[float, float, float, float]:
    return (np.cos(angle / 2), np.sin(angle / 2), 0.0, 0.0)


def _look_at(pos: np.ndarray, target: np.ndarray) -> str:
    forward = (target - pos) / np.linalg.norm(target - pos)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return _v([*right, *up])


def _grid_geoms(space: TaskSpace, cells: Iterable[Cell]) -> list[str]:
    """Tiles at the cells and lines between neighbours, on the table under the tool."""
    cells = sorted(set(cells))
    tool_axis = np.array([0.0, 0.0, 1.0])
    from scipy.spatial.transform import Rotation

    tool_axis = Rotation.from_rotvec(space.tool_rotation).apply(tool_axis)

    def drawn(cell: Cell) -> np.ndarray:
        p = space.cell_position(cell)
        if abs(tool_axis[2]) > 0.5:  # tool points at the table: draw straight below
            return np.array([p[0], p[1], 0.0015])
        return p + 0.02 * tool_axis  # vertical plane: draw on a board behind the tool

    tile = 0.3 * space.spacing
    out = []
    for cell in cells:
        out.append(
            f'<geom name="cell_{cell[0]}_{cell[1]}" type="box" pos="{_v(drawn(cell))}" '
            f'size="{tile:.4g} {tile:.4g} 0.001" rgba="0.15 0.15 0.15 1" '
            'contype="0" conaffinity="0"/>'
        )
    index = 0
    cell_set = set(cells)
    for cell in cells:
        for step in ((1, 0), (0, 1)):
            other = (cell[0] + step[0], cell[1] + step[1])
            if other in cell_set:
                out.append(
                    f'<geom name="edge_{index}" type="capsule" size="0.002" '
                    f'fromto="{_v(drawn(cell))} {_v(drawn(other))}" rgba="0.3 0.3 0.3 1" '
                    'contype="0" conaffinity="0"/>'
                )
                index += 1
    return out


def build_mjcf(
    kinematics: DHParameters = UR5,
    space: TaskSpace | None = None,
    cells: Iterable[Cell] = (),
    timestep: float = 0.002,
    arm: bool = True,
) -> str:
    """MJCF text of the scene; ``cells`` are drawn on the table for ``space``.

    ``arm=False`` leaves the arm out (for attaching another model of it).
    """
    space = space or TaskSpace(kinematics=kinematics)
    centre = space.origin
    scene_pos = np.array([centre[0] + 0.95, centre[1], centre[2] + 0.75])
    lines = [
        f'<mujoco model="errloop-{kinematics.name}">',
        '<compiler angle="radian" autolimits="true"/>',
        # nothing in the scene collides (the safety box keeps the tool off the table)
        (
            f'<option timestep="{timestep:g}" integrator="implicitfast">'
            '<flag contact="disable"/></option>'
        ),
        '<visual><global offwidth="1920" offheight="1080"/></visual>',
        "<asset>",
        (
            '<texture name="floor" type="2d" builtin="checker" rgb1="0.5 0.5 0.5" '
            'rgb2="0.45 0.45 0.45" width="256" height="256"/>'
        ),
        '<material name="floor" texture="floor" texrepeat="8 8"/>',
        "</asset>",
        "<default>",
        '<joint damping="2" armature="0.05"/>',
        '<geom contype="0" conaffinity="0" density="1500" rgba="0.7 0.75 0.8 1"/>',
        "</default>",
        "<worldbody>",
        '<light name="key" pos="1 -1 2.5" dir="-0.3 0.3 -1" directional="true"/>',
        (
            '<light name="fill" pos="-1 1 2" dir="0.3 -0.2 -1" directional="true" '
            'diffuse="0.4 0.4 0.4"/>'
        ),
        '<geom name="floor" type="plane" pos="0 0 -0.74" size="3 3 0.1" material="floor"/>',
        (
            f'<geom name="table" type="box" pos="{centre[0]:.4g} {centre[1]:.4g} -0.02" '
            'size="0.6 0.8 0.02" rgba="0.85 0.82 0.75 1"/>'
        ),
        *_grid_geoms(space, cells),
        (
            f'<camera name="scene" pos="{_v(scene_pos)}" xyaxes="{_look_at(scene_pos, centre)}" '
            'fovy="50"/>'
        ),
        (
            f'<camera name="top" pos="{centre[0]:.4g} {centre[1]:.4g} 1.6" xyaxes="0 1 0 -1 0 0" '
            'fovy="45"/>'
        ),
    ]
    if not arm:
        return "\n".join([*lines, "</worldbody>", "</mujoco>"])
    lines.append('<body name="base" pos="0 0 0">')
    lines.append(
        '<geom name="base_geom" type="cylinder" size="0.075 0.04" pos="0 0 0.04" '
        'rgba="0.3 0.3 0.35 1"/>'
    )
    closers = ["</body>"]
    pos, quat = np.zeros(3), (1.0, 0.0, 0.0, 0.0)
    for i, name in enumerate(JOINT_NAMES):
        r = _LINK_RADIUS[i]
        d, a = kinematics.d[i], kinematics.a[i]
        lines.append(f'<body name="{name}_link" pos="{_v(pos)}" quat="{_v(quat)}" gravcomp="1">')
        lines.append(
            f'<joint name="{name}" axis="0 0 1" range="{kinematics.lower[i]:.6g} '
            f'{kinematics.upper[i]:.6g}"/>'
        )
        lines.append(
            f'<geom name="{name}_housing" type="cylinder" size="{r:.3g} {r:.3g}" '
            'rgba="0.25 0.45 0.7 1"/>'
        )
        if abs(d) > 1e-9:
            lines.append(f'<geom type="capsule" size="{r * 0.8:.3g}" fromto="0 0 0 0 0 {d:.6g}"/>')
        if abs(a) > 1e-9:
            size, fromto = f"{r * 0.8:.3g}", f"0 0 {d:.6g} {a:.6g} 0 {d:.6g}"
            lines.append(f'<geom type="capsule" size="{size}" fromto="{fromto}"/>')
        closers.append("</body>")
        pos, quat = np.array([a, 0.0, d]), _quat_x(kinematics.alpha[i])
    lines.append(f'<body name="tool0" pos="{_v(pos)}" quat="{_v(quat)}">')
    lines.append('<site name="tool" size="0.005" rgba="1 1 1 0"/>')
    lines.append(
        '<geom name="flange" type="cylinder" size="0.032 0.006" pos="0 0 -0.006" '
        'rgba="0.2 0.2 0.2 1"/>'
    )
    lines.append('<geom name="ee_marker" type="sphere" size="0.018" rgba="0.9 0.05 0.05 1"/>')
    closers.append("</body>")
    lines.extend(reversed(closers))
    lines.append("</worldbody>")
    lines.append("<actuator>")
    for i, name in enumerate(JOINT_NAMES):
        lines.append(
            f'<position name={quoteattr(name)} joint={quoteattr(name)} kp="{_KP[i]:g}" '
            f'kv="{_KV[i]:g}"/>'
        )
    lines.append("</actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines)


def load_model(
    kinematics: DHParameters = UR5,
    space: TaskSpace | None = None,
    cells: Iterable[Cell] = (),
    timestep: float = 0.002,
) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(kinematics, space, cells, timestep))


def menagerie_ur5e_xml(root: str | None = None) -> Path | None:
    """The Menagerie UR5e model under ``root`` (default ``$MENAGERIE_ROOT``), or None if unset.

    Raises :class:`MenagerieError` naming the variable and the missing file for a bad path.
    """
    root = os.environ.get("MENAGERIE_ROOT") if root is None else root
    if not root:
        return None
    path = Path(root).expanduser() / "universal_robots_ur5e" / "ur5e.xml"
    if not path.is_file():
        raise MenagerieError(
            f"MENAGERIE_ROOT={root!r}: expected the UR5e model at {path} (a local checkout of "
            "github.com/google-deepmind/mujoco_menagerie); unset MENAGERIE_ROOT to use the "
            "built-in UR5"
        )
    return path


def _body_pose(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.xmat[body].reshape(3, 3)
    T[:3, 3] = data.xpos[body]
    return T


def load_menagerie_model(
    xml: Path,
    kinematics: DHParameters,
    space: TaskSpace,
    cells: Iterable[Cell] = (),
    timestep: float = 0.002,
) -> mujoco.MjModel:
    """The lab scene with the Menagerie UR5e in it, its tool site on the DH flange.

    The Menagerie arm is built from meshes and its own frames; its joint angles are the
    controller's, but its base and flange frames differ from the DH ones by fixed
    transforms. They are found here (a base rotation about z, then the flange offset) and
    checked on random configurations, so the task space's inverse kinematics drive it;
    a model that does not fit the DH table within 1 cm raises :class:`MenagerieError`.
    """

    def compile_with(base_yaw: float, flange: np.ndarray | None) -> mujoco.MjModel:
        scene = mujoco.MjSpec.from_string(build_mjcf(kinematics, space, cells, timestep, arm=False))
        robot = mujoco.MjSpec.from_file(str(xml))
        frame = scene.worldbody.add_frame()
        frame.quat = [np.cos(base_yaw / 2), 0.0, 0.0, np.sin(base_yaw / 2)]
        scene.attach(robot, prefix="arm/", frame=frame)
        if flange is not None:
            wrist = scene.body("arm/wrist_3_link")
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, flange[:3, :3].flatten())
            site = wrist.add_site()
            site.name, site.pos, site.quat = "tool", flange[:3, 3], quat
            marker = wrist.add_geom()
            marker.name, marker.type = "ee_marker", mujoco.mjtGeom.mjGEOM_SPHERE
            marker.size, marker.pos, marker.rgba = (
                [0.018, 0, 0],
                flange[:3, 3],
                [0.9, 0.05, 0.05, 1],
            )
            marker.contype = marker.conaffinity = 0
        try:
            return scene.compile()
        except Exception as exc:  # MuJoCo reports compile errors as plain exceptions
            raise MenagerieError(f"{xml}: cannot compile the Menagerie UR5e: {exc}") from exc

    rng = np.random.default_rng(0)
    samples = [np.zeros(6), *rng.uniform(-2.0, 2.0, (5, 6))]

    def fit(model: mujoco.MjModel) -> tuple[float, np.ndarray]:
        data = mujoco.MjData(model)
        qadr = [model.joint(n).qposadr[0] for n in MENAGERIE_JOINTS]
        body = model.body("arm/wrist_3_link").id
        poses = []
        for q in samples:
            data.qpos[qadr] = q
            mujoco.mj_kinematics(model, data)
            poses.append(_body_pose(model, data, body))
        F = np.linalg.inv(kinematics.fk(samples[0])) @ poses[0]  # DH flange -> wrist body
        err = max(
            float(np.max(np.abs(kinematics.fk(q) @ F - T)))
            for q, T in zip(samples, poses, strict=True)
        )
        return err, F

    first = compile_with(0.0, None)
    best = min(
        (fit(compile_with(yaw, None) if yaw else first)[0], yaw)
        for yaw in np.radians([0.0, 90.0, 180.0, 270.0])
    )
    err, yaw = best
    if err > MENAGERIE_TOLERANCE:
        raise MenagerieError(
            f"{xml}: the model does not match the {kinematics.name} DH parameters "
            f"(off by {err:.3f} m/rad); is it the UR5e?"
        )
    _, F = fit(compile_with(yaw, None))
    return compile_with(yaw, np.linalg.inv(F))
