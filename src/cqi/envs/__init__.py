"""Environments; importing ``cqi`` registers them with Gymnasium.

======================== ============ ========= ============= ===========
id                       actions      hole      observation   past flag
======================== ============ ========= ============= ===========
cqi/RobotNav-v0          paper (4)    fixed     polar         no
cqi/RobotNavA-v0         authors (3)  fixed     polar         no
cqi/RobotNavB-v0         authors (3)  fixed     cartesian     yes
cqi/RobotNavRandom-v0    paper (4)    random    polar         no
======================== ============ ========= ============= ===========

Any constructor argument can be overridden: ``gymnasium.make("cqi/RobotNav-v0",
observation="cartesian")``. Without ``import cqi``, ``gymnasium.make("cqi:cqi/RobotNav-v0")``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym

from cqi.core.lazy import submodules

if TYPE_CHECKING:
    from cqi.envs.robotnav import RobotNavEnv

ENTRY_POINT = "cqi.envs.robotnav:RobotNavEnv"  # (imported by Gymnasium when one is made)
PRESETS = {
    "cqi/RobotNav-v0": dict(action_set="paper", observation="polar", past_obstacle_flag=False, random_hole=False),
    "cqi/RobotNavA-v0": dict(action_set="authors", observation="polar", past_obstacle_flag=False, random_hole=False),
    "cqi/RobotNavB-v0": dict(action_set="authors", observation="cartesian", past_obstacle_flag=True, random_hole=False),
    "cqi/RobotNavRandom-v0": dict(action_set="paper", observation="polar", past_obstacle_flag=False, random_hole=True),
}


def register_envs() -> None:
    for env_id, kwargs in PRESETS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=ENTRY_POINT, kwargs=kwargs)


register_envs()


_submodule = submodules("cqi.envs")


def __getattr__(name: str) -> Any:
    if name == "RobotNavEnv":  # imported when first used: its compiled dynamics load numba
        from cqi.envs.robotnav import RobotNavEnv

        return RobotNavEnv
    return _submodule(name)  # (cqi.envs.compiled, ...)


__all__ = ["PRESETS", "RobotNavEnv", "register_envs"]
