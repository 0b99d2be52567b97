"""The Gymnasium grid-reaching environment."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from errloop.core.learning.grids import line_grid
from errloop.sims.study.grid_env import ENV_ID, GridReachEnv

RIGHT, LEFT, UP, DOWN = range(4)


@pytest.mark.parametrize("kwargs", [{}, {"accuracy": 0.6, "target": (3, 0),
                                          "targets": "horizontal"},
                                    {"grid": line_grid(7, "vertical"), "correct_rate": 0.9,
                                     "error_rate": 0.7, "render_mode": "ansi"}])
def test_passes_the_gymnasium_checker(kwargs):
    env = gym.make(ENV_ID, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings count as failures
        check_env(env.unwrapped)
    env.close()


def test_rewards_come_from_the_simulated_critic():
    env = GridReachEnv(target=(0, 3), accuracy=1.0, max_steps=20)
    obs, info = env.reset(seed=0)
    assert obs == 12 and info["target"] == (0, 3)
    obs, reward, term, trunc, info = env.step(RIGHT)  # away from the target
    assert reward == -1.0 and info["error"] and info["errp"] and not term
    env.reset(seed=0)
    total = 0.0
    for _ in range(3):
        obs, reward, term, trunc, info = env.step(UP)
        total += reward
    assert term and not trunc and total == 100.0 and info["cell"] == (0, 3)
    assert obs == env.grid.index[(0, 3)]


def test_off_grid_move_stays_and_counts_as_error():
    env = GridReachEnv(target=(0, 3), accuracy=1.0)
    env.reset(seed=1)
    for _ in range(3):
        env.step(UP)
    assert env.cell == (0, 3)
    env.reset(seed=1, options={"target": (0, -3)})
    for _ in range(3):
        env.step(UP)
    _obs, reward, *_ , info = env.step(UP)
    assert info["cell"] == (0, 3) and info["error"] and reward == -1.0


def test_truncates_and_is_deterministic_for_a_seed():
    def episode(seed):
        env = GridReachEnv(accuracy=0.7, max_steps=15)
        env.reset(seed=seed)
        env.action_space.seed(seed)
        out = []
        while True:
            _, r, term, trunc, info = env.step(env.action_space.sample())
            out.append((r, info["cell"]))
            if term or trunc:
                return out, trunc

    a, b = episode(3), episode(3)
    assert a == b
    assert any(episode(s)[1] for s in range(5))
    with pytest.raises(ValueError, match="invalid action"):
        GridReachEnv().step(7)
    with pytest.raises(ValueError, match="not a cell"):
        GridReachEnv(target=(9, 9))
    with pytest.raises(ValueError, match="error_rate"):
        GridReachEnv(error_rate=1.5)


def test_ansi_render_shows_robot_and_target():
    env = GridReachEnv(target=(0, -3), render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    lines = text.splitlines()
    assert len(lines) == 7 and "R" in lines[3] and "T" in lines[6]
    assert np.sum([line.count(".") for line in lines]) == 23


def test_gym_make_works_after_import_errloop_alone():
    import subprocess
    import sys

    code = ("import errloop, gymnasium as gym\n"
            "env = gym.make('errloop/GridReach-v0')\n"
            "obs, info = env.reset(seed=0)\n"
            "print(type(env.unwrapped).__name__, info['target'])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd="/")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("GridReachEnv")
    assert ENV_ID in __import__("errloop").GYM_ENVS
