"""UR5 kinematics, task space, quintic trajectories and the config's reachability check."""

import mujoco
import numpy as np
import pytest

from errloop.core.learning.grids import diamond_grid, line_grid
from errloop.core.robot.task_space import TaskSpace, TaskSpaceError, session_cells
from errloop.core.robot.trajectory import Quintic, min_duration
from errloop.core.robot.ur5_kinematics import UR5, matrix_to_pose, pose_to_matrix
from errloop.core.runtime.config import ConfigError, parse_config
from errloop.sims.arm.ur5_model import MenagerieError, build_mjcf, load_model, menagerie_ur5e_xml


def test_ik_round_trip_random_configurations():
    rng = np.random.default_rng(0)
    for _ in range(300):
        q = rng.uniform(-np.pi, np.pi, 6)
        T = UR5.fk(q)
        solutions = UR5.ik(T)
        assert len(solutions) >= 1
        for s in solutions:
            assert np.allclose(UR5.fk(s), T, atol=1e-8)
        wrapped = [np.max(np.abs((s - q + np.pi) % (2 * np.pi) - np.pi)) for s in solutions]
        assert min(wrapped) < 1e-6  # the original configuration is among the solutions


def test_ik_out_of_reach_is_empty():
    assert len(UR5.ik(pose_to_matrix([1.5, 0.0, 0.1, np.pi, 0, 0]))) == 0
    assert UR5.ik_closest(pose_to_matrix([1.5, 0.0, 0.1, np.pi, 0, 0]), np.zeros(6)) is None


def test_ik_round_trip_for_every_cell_of_the_session():
    config = parse_config("")
    space = TaskSpace.from_config(config.robot)
    cells = session_cells(config)
    assert set(diamond_grid(3).cells) <= set(cells)
    assert set(line_grid(7, "vertical").cells) <= set(cells)
    previous = None
    for cell in cells:
        q = space.joints_for_cell(cell)
        pose = UR5.fk_pose(q)
        assert np.allclose(pose[:3], space.cell_position(cell), atol=1e-9)
        assert np.allclose(
            pose_to_matrix(pose)[:3, :3],
            pose_to_matrix(space.pose(space.cell_position(cell)))[:3, :3],
            atol=1e-9,
        )
        assert UR5.within_limits(q)
        # same arm posture everywhere (elbow up, wrist down): no joint flips between cells
        if previous is not None:
            assert np.max(np.abs(q - previous)) < np.radians(90)
        previous = q


def test_cells_are_spaced_on_the_plane():
    space = TaskSpace(spacing=0.05)
    assert np.allclose(space.cell_position((1, 0)) - space.cell_position((0, 0)), [0.0, 0.05, 0.0])
    assert np.allclose(space.cell_position((0, 1)) - space.cell_position((0, 0)), [-0.05, 0.0, 0.0])
    assert np.allclose(space.normal, [0, 0, 1])


def test_pose_matrix_round_trip():
    pose = np.array([0.3, -0.2, 0.4, 0.1, -2.0, 0.5])
    assert np.allclose(matrix_to_pose(pose_to_matrix(pose)), pose)


def test_unreachable_cells_are_named_at_config_load():
    text = (
        "[robot]\norigin = [0.55, 0.0, 0.1]\nspacing = 0.15\nbox_min = [-2, -2, -2]\n"
        "box_max = [2, 2, 2]\n"
    )
    with pytest.raises(ConfigError) as info:
        parse_config(text, source="lab.toml")
    message = str(info.value)
    assert message.startswith("lab.toml:1: robot: ")
    assert "2 unreachable cell(s)" in message
    assert "(0, -3) at [1.0, 0.0, 0.1] m: out of reach" in message
    assert "(0, 3) at [0.1, 0.0, 0.1] m: out of reach" in message
    assert "(0, 0)" not in message  # reachable cells are not listed


def test_cells_outside_the_safety_box_are_named():
    with pytest.raises(
        ConfigError,
        match=r"\(3, 0\) at \[0.45, 0.18, 0.1\] m: outside the "
        r"safety box",
    ):
        parse_config("[robot]\nbox_max = [0.75, 0.15, 0.6]\n")


def test_singular_cells_are_named():
    # the wrist right next to the base axis: the base joint's angle becomes undetermined
    with pytest.raises(TaskSpaceError, match="shoulder singularity"):
        TaskSpace(origin=(0.115, 0.0, 0.4), box_min=(-1, -1, 0), box_max=(1, 1, 1)).check([(0, 0)])


def test_bad_plane_axes_are_rejected():
    with pytest.raises(ConfigError, match="must be orthogonal"):
        parse_config("[robot]\nx_axis = [1, 0, 0]\ny_axis = [1, 1, 0]\n")
    with pytest.raises(ConfigError, match="zero vector"):
        parse_config("[robot]\nx_axis = [0, 0, 0]\n")


def test_joint_speed_limit_range_from_config():
    with pytest.raises(ConfigError, match="above the maximum 180"):
        parse_config("[robot]\nmax_joint_speed_deg_s = 200\n")


def test_quintic_is_smooth_and_respects_min_duration():
    q0, q1 = np.zeros(6), np.array([0.5, -0.2, 0.3, 0, 0, 0.1])
    vmax, amax = 1.0, 2.0
    T = min_duration(q1 - q0, vmax, amax)
    traj = Quintic.between(0.0, T, q0, q1)
    ts = np.linspace(0, T, 2001)
    qs = np.array([traj.evaluate(t)[0] for t in ts])
    vs = np.array([traj.evaluate(t)[1] for t in ts])
    accs = np.array([traj.evaluate(t)[2] for t in ts])
    assert np.allclose(qs[0], q0) and np.allclose(qs[-1], q1)
    assert np.allclose(vs[[0, -1]], 0) and np.allclose(accs[[0, -1]], 0, atol=1e-9)
    assert np.max(np.abs(vs)) <= vmax + 1e-6 and np.max(np.abs(accs)) <= amax + 1e-6
    # one of the two limits is reached (the duration is the shortest allowed)
    assert np.isclose(np.max(np.abs(vs)), vmax, rtol=1e-3) or np.isclose(
        np.max(np.abs(accs)), amax, rtol=1e-3
    )
    # numerical derivative matches the analytic velocity
    assert np.allclose(np.gradient(qs[:, 0], ts), vs[:, 0], atol=1e-3)


def test_quintic_from_a_moving_state():
    v0 = np.array([1.0, 0, 0, 0, 0, 0])
    traj = Quintic.between(2.0, 0.5, np.zeros(6), np.full(6, 0.1), v0=v0)
    q, v, _ = traj.evaluate(2.0)
    assert np.allclose(v, v0) and np.allclose(q, 0)
    q, v, _ = traj.evaluate(2.5)
    assert np.allclose(q, 0.1) and np.allclose(v, 0)


def test_move_duration_stretches_to_the_limits():
    space = TaskSpace()
    q0, q1 = space.joints_for_cell((0, 0)), space.joints_for_cell((3, 0))
    d = space.move_duration(q0, q1, 0.2)
    assert d > 0.2
    assert np.isclose(d, min_duration(q1 - q0, space.max_speed, space.max_acceleration))
    assert space.move_duration(q0, q1, 5.0) == 5.0


def test_mujoco_model_matches_the_dh_kinematics():
    model = load_model(cells=diamond_grid(3).cells)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    site = model.site("tool").id
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        T = UR5.fk(q)
        assert np.allclose(data.site_xpos[site], T[:3, 3], atol=1e-12)
        assert np.allclose(data.site_xmat[site].reshape(3, 3), T[:3, :3], atol=1e-12)


def test_scene_has_what_the_camera_needs():
    model = load_model(cells=diamond_grid(3).cells)
    for name in ("scene", "top"):
        assert model.camera(name).id >= 0
    assert model.geom("ee_marker").rgba[0] > 0.8
    assert model.geom("table").id >= 0
    assert model.geom("cell_0_3").id >= 0 and model.geom("cell_-3_0").id >= 0
    tiles = [
        model.geom(i).name for i in range(model.ngeom) if model.geom(i).name.startswith("cell_")
    ]
    assert len(tiles) == 25
    edges = [
        model.geom(i).name for i in range(model.ngeom) if model.geom(i).name.startswith("edge_")
    ]
    assert len(edges) == 36  # the diamond's 36 links
    assert '<camera name="scene"' in build_mjcf()


def test_menagerie_root_unset_or_bad(monkeypatch, tmp_path):
    monkeypatch.delenv("MENAGERIE_ROOT", raising=False)
    assert menagerie_ur5e_xml() is None
    with pytest.raises(
        MenagerieError,
        match=r"MENAGERIE_ROOT=.*expected the UR5e model at .*"
        r"universal_robots_ur5e/ur5e.xml",
    ):
        menagerie_ur5e_xml(str(tmp_path))


def test_cli_names_unreachable_cells(tmp_path, capsys):
    from errloop.cli.main import main

    config = tmp_path / "far.toml"
    config.write_text(
        f"[session]\noutput_dir = '{tmp_path}'\n"
        "[robot]\norigin = [0.8, 0.0, 0.1]\nbox_max = [2, 2, 2]\n"
    )
    assert main(["run", str(config)]) == 2
    err = capsys.readouterr().err
    assert "invalid config" in err and "far.toml:3: robot: 4 unreachable cell(s)" in err
    assert "(0, -3) at [0.98, 0.0, 0.1] m: out of reach" in err


def _fake_menagerie(root):
    """A Menagerie-shaped UR5e: its names, its base turned about z, no meshes."""
    from errloop.core.robot.ur5_kinematics import UR5E
    from errloop.sims.arm.ur5_model import JOINT_NAMES

    text = build_mjcf(UR5E).replace(
        '<body name="base" pos="0 0 0">', '<body name="base" pos="0 0 0" quat="0 0 0 1">'
    )
    for name in JOINT_NAMES:
        text = text.replace(f'<joint name="{name}"', f'<joint name="{name}_joint"')
        text = text.replace(f'joint="{name}"', f'joint="{name}_joint"')
    folder = root / "universal_robots_ur5e"
    folder.mkdir()
    (folder / "ur5e.xml").write_text(text)
    return folder / "ur5e.xml"


def test_menagerie_layout_is_calibrated_onto_the_dh_kinematics(tmp_path, monkeypatch):
    from errloop.core.robot.ur5_kinematics import UR5E
    from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend

    _fake_menagerie(tmp_path)
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    xml = menagerie_ur5e_xml()
    space = TaskSpace(kinematics=UR5E)
    backend = MujocoUR5Backend(space, cells=diamond_grid(3).cells, menagerie=xml)
    assert backend.model.camera("scene").id >= 0 and backend.model.geom("ee_marker").id >= 0
    assert np.allclose(backend.tool_pose()[:3], space.cell_position((0, 0)), atol=1e-6)
    backend.move_joints(space.joints_for_cell((2, 1)), 1.0)
    backend.advance(1.5)
    assert np.allclose(backend.tool_pose()[:3], space.cell_position((2, 1)), atol=3e-4)


def test_menagerie_model_that_does_not_fit_is_refused(tmp_path):
    from errloop.sims.arm.ur5_model import load_menagerie_model

    xml = _fake_menagerie(tmp_path)  # a UR5e model, checked against the UR5's table
    with pytest.raises(MenagerieError, match="does not match the ur5 DH parameters"):
        load_menagerie_model(xml, UR5, TaskSpace())


@pytest.mark.parametrize("seed", range(5))
def test_a_plan_evaluated_at_many_times_is_evaluated_at_each(seed):
    rng = np.random.default_rng(seed)
    traj = Quintic.between(rng.uniform(0, 5), rng.uniform(0.2, 2), rng.normal(size=6),
                           rng.normal(size=6), v0=rng.normal(size=6), a0=rng.normal(size=6))
    ts = np.concatenate([[traj.t0 - 0.1, traj.t0, traj.t_end, traj.t_end + 1],
                         rng.uniform(traj.t0, traj.t_end, 50)])
    q, v = traj.evaluate_many(ts)
    for t, qi, vi in zip(ts, q, v, strict=True):
        q1, v1, _ = traj.evaluate(t)
        assert np.array_equal(qi, q1) and np.array_equal(vi, v1)  # to the bit
