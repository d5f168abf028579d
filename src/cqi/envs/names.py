"""Feature and action names of Gymnasium's own environments, from their documentation.

Gymnasium's environments carry no names for their observation entries or actions, so a tree
learnt on them would read ``x2 < 0.020 -> a1``. These are the names their docstrings give
(shortened to identifiers), looked up by the unwrapped environment's class; an environment that
sets ``feature_names`` / ``action_names`` itself (as RobotNav does) keeps its own.
"""

from __future__ import annotations

import importlib
from typing import Any

import gymnasium as gym

# (module, class): (feature names, action names)
KNOWN: dict[tuple[str, str], tuple[tuple[str, ...], tuple[str, ...]]] = {
    ("gymnasium.envs.classic_control.cartpole", "CartPoleEnv"): (
        ("cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"),
        ("push_left", "push_right"),
    ),
    ("gymnasium.envs.classic_control.mountain_car", "MountainCarEnv"): (
        ("position", "velocity"),
        ("accelerate_left", "no_accel", "accelerate_right"),
    ),
    ("gymnasium.envs.classic_control.acrobot", "AcrobotEnv"): (
        ("cos_theta1", "sin_theta1", "cos_theta2", "sin_theta2", "theta1_velocity", "theta2_velocity"),
        ("torque_neg", "torque_zero", "torque_pos"),
    ),
    # Box action spaces: the leaves' actions are named by their values (cqi.core.actions).
    ("gymnasium.envs.classic_control.pendulum", "PendulumEnv"): (("cos_theta", "sin_theta", "angular_velocity"), ()),
    ("gymnasium.envs.classic_control.continuous_mountain_car", "Continuous_MountainCarEnv"): (
        ("position", "velocity"),
        (),
    ),
    ("gymnasium.envs.box2d.lunar_lander", "LunarLander"): (
        ("x", "y", "x_velocity", "y_velocity", "angle", "angular_velocity", "left_leg_contact", "right_leg_contact"),
        ("noop", "fire_left", "fire_main", "fire_right"),
    ),
}


def known_names(env: Any) -> tuple[list[str], list[str]] | None:
    """The documented (feature, action) names of ``env`` when it is one of Gymnasium's own and no
    wrapper changes its observations or actions (an ``ObservationWrapper`` or ``ActionWrapper``
    may give the same shapes other meanings)."""
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, (gym.ObservationWrapper, gym.ActionWrapper)):
            return None
        layer = layer.env
    cls = type(getattr(env, "unwrapped", env))
    for (module, name), names in KNOWN.items():
        if cls.__module__ != module or cls.__name__ != name:
            continue
        try:  # the very class, not a namesake
            if getattr(importlib.import_module(module), name) is not cls:
                return None
        except ImportError:  # LunarLander without Box2D cannot be this class
            return None
        features, actions = names
        return list(features), list(actions)
    return None
