"""errloop: closed-loop robot learning from EEG error-related potentials.

The subpackages live in top-level folders (``core/`` is ``errloop.core``, ...; see
pyproject.toml). Importing ``errloop`` registers the Gymnasium environments, so
``gymnasium.make("errloop/GridReach-v0")`` works after ``import errloop``; Gymnasium loads
no plugins by itself.
"""

from __future__ import annotations

__all__ = ["GYM_ENVS"]

#: Gymnasium id -> entry point of each environment the package provides.
GYM_ENVS = {"errloop/GridReach-v0": "errloop.sims.study.grid_env:GridReachEnv"}


def _register_gym_envs() -> None:
    import gymnasium

    for env_id, entry_point in GYM_ENVS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)


_register_gym_envs()
