"""What the studio can do with a policy's environment: evaluate, picture episodes, draw
RobotNav's action map, give observations to explain; and, when it cannot, why (for the page).

The environment is the one ``cqi eval`` would use: ``--env`` when given, else the one the policy
records (``cqi.envs.making.choose_env``), made the same way, so that the page's evaluation is
exactly ``cqi eval POLICY.json --steps N --epsilon E --seed S``.
"""

from __future__ import annotations

import base64
import io
import os
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.envs.making import EnvChoice, choose_env
from cqi.policy.tree_policy import TreePolicy
from cqi.studio.views import space_bounds
from cqi.training.evaluation import evaluate
from cqi.training.fused import fused_chain
from cqi.training.loop import check_env

FRAME_SIDE = 360  # pixels: longest side of an episode's frames in the page
ACTION_MAP_RESOLUTION = 160


def one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def data_url(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


class StudioEnv:
    """The environment of a studio session and what it offers. Each ability is None when
    available, else the reason it is not (``no_env``, ``no_episodes``, ``no_action_map``)."""

    def __init__(self, policy: TreePolicy, env_id: str | None = None) -> None:
        """``env_id`` given (``--env``): it must be made and fit the policy, else ``ValueError``.
        Not given: the environment the policy records, and when it has none, or it cannot be
        made or does not fit, the reason is kept for the page instead."""
        self.choice: EnvChoice | None = None
        self.no_env: str | None = None
        self.no_episodes: str | None = None
        self.no_action_map: str | None = None
        self.compiled = False
        self.robotnav: dict[str, Any] | None = None
        self.fps = 8
        low = high = None
        try:
            self.choice = choose_env(env_id, policy.metadata)
            env = self.choice.make()
        except ValueError as e:
            if env_id is not None:
                raise
            self.choice = None
            message = one_line(e)
            if "does not record" in message:
                message = "the policy does not record its environment; restart the studio with --env ID"
            self.no_env = message
            env = None
        if env is not None:
            try:
                check_env(policy, env)
                low, high = getattr(env.observation_space, "low", None), getattr(env.observation_space, "high", None)
                env.reset(seed=0)  # (compiled twins are offered once the environment has been reset)
                self.compiled = fused_chain(env, policy.action_set) is not None
                self.robotnav = robotnav_world(env)
            except (ValueError, TypeError) as e:
                self.no_env = f"{self.describe()} does not fit this policy: {one_line(e)}"
                if env_id is not None:
                    raise ValueError(self.no_env) from None
            finally:
                env.close()
        self.low, self.high = space_bounds(low, high, policy.n_features)
        if self.no_env is not None:
            self.no_episodes = self.no_action_map = self.no_env
            return
        self.no_episodes = self._probe_rendering()
        if self.robotnav is None:
            self.no_action_map = f"the action map draws RobotNav's world; {self.choice.id} is not RobotNav"

    def describe(self) -> str:
        if self.choice is None:
            return "no environment"
        return self.choice.id if self.choice.source == "--env" else f"{self.choice.id} ({self.choice.source})"

    def make_kwargs(self) -> dict[str, Any]:
        assert self.choice is not None
        kwargs = dict(self.choice.kwargs)
        if self.choice.max_episode_steps:
            kwargs["max_episode_steps"] = self.choice.max_episode_steps
        return kwargs

    def _probe_rendering(self) -> str | None:
        """None if the environment draws ``rgb_array`` frames, else why not."""
        assert self.choice is not None
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame-drawn environments need no screen
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        env = None
        try:
            env = self.choice.make(render_mode="rgb_array")
            modes = env.metadata.get("render_modes") or []
            if "rgb_array" not in modes:
                return f"{self.choice.id} cannot draw frames (no rgb_array rendering)"
            self.fps = int(min(max(int(env.metadata.get("render_fps") or 8), 4), 30))
            env.reset(seed=0)
            frame = np.asarray(env.render())
            if frame.ndim != 3 or frame.shape[2] != 3:
                return f"{self.choice.id} draws no RGB frames (render gave shape {frame.shape})"
        except Exception as e:  # anything the environment's renderer raises: say it, do not break
            return f"{self.choice.id} cannot draw frames: {one_line(e)}"
        finally:
            if env is not None:
                env.close()
        return None

    # -- the work the page asks for ------------------------------------------------------
    def evaluate(self, policy: TreePolicy, steps: int, epsilon: float, seed: int) -> dict[str, Any]:
        """``cqi.evaluate`` on a fresh environment made as ``cqi eval`` makes it."""
        assert self.choice is not None
        env = self.choice.make()
        try:
            result = evaluate(policy, env, steps=steps, epsilon=epsilon, seed=seed)
        finally:
            env.close()
        return result.to_dict()

    def episode(self, policy: TreePolicy, seed: int, epsilon: float, max_steps: int) -> dict[str, Any]:
        """The first episode ``evaluate`` plays at this seed and epsilon, as an animated GIF."""
        from cqi.plots.episodes import record_episode

        assert self.choice is not None
        frames, reward, success = record_episode(
            policy, self.choice.id, seed=seed, epsilon=epsilon, max_steps=max_steps, **self.make_kwargs()
        )
        steps = len(frames) - 1
        gif, last, size = encode_gif(frames, self.fps)
        del frames
        return {
            "gif": data_url(gif, "image/gif"),
            "last": data_url(last, "image/png"),
            "width": size[0],
            "height": size[1],
            "reward": float(reward),
            "success": success,
            "steps": steps,
            "cut": steps >= max_steps,
        }

    def observation_at(self, x: float, y: float) -> np.ndarray:
        """RobotNav's observation with the robot at ``(x, y)`` (and the hole where the action
        map draws it), from the environment's own ``reset(options=...)``."""
        if self.robotnav is None or self.choice is None:
            raise ValueError(self.no_action_map or "not a RobotNav environment")
        env = self.choice.make()
        try:
            obs, _ = env.reset(seed=0, options={"agent_pos": (x, y), "hole_pos": tuple(self.robotnav["hole"])})
        finally:
            env.close()
        return np.asarray(obs, dtype=np.float64)

    def start_state(self, seed: int) -> np.ndarray:
        """The environment's start observation for ``reset(seed=seed)``."""
        if self.choice is None:
            raise ValueError(self.no_env or "no environment")
        env = self.choice.make()
        try:
            obs, _ = env.reset(seed=seed)
        finally:
            env.close()
        return np.asarray(obs, dtype=np.float64)

    def action_maps(self, original: TreePolicy, edited: TreePolicy) -> dict[str, Any]:
        """RobotNav's action maps of both policies (PNG data URLs) and the share of the world
        where they differ."""
        from cqi.plots.tree import plot_action_map, world_actions

        assert self.robotnav is not None
        world = self.robotnav
        out: dict[str, Any] = {"hole": list(world["hole"]), "note": world["note"]}
        grids = []
        for name, policy in (("original", original), ("edited", edited)):
            fig = plot_action_map(
                policy,
                polar=world["polar"],
                past_flag=world["past_flag"],
                hole=world["hole"],
                resolution=ACTION_MAP_RESOLUTION,
                title=f"{name}: the action in each position",
            )
            buffer = io.BytesIO()
            fig.savefig(buffer, format="png", dpi=90)
            fig.clear()
            out[name] = data_url(buffer.getvalue(), "image/png")
            grids.append(world_actions(policy, world["hole"], world["polar"], world["past_flag"], 200))
        out["changed_share"] = float(np.mean(grids[0] != grids[1]))
        return out


def robotnav_world(env: gym.Env) -> dict[str, Any] | None:
    """How RobotNav's action map is drawn for ``env`` (as ``cqi show --format map`` does):
    its observation kind and its fixed hole; None if ``env`` is not RobotNav."""
    from cqi.envs.robotnav import FIXED_HOLE

    base = env.unwrapped
    if not (hasattr(base, "polar") and hasattr(base, "past_obstacle_flag") and hasattr(base, "random_hole")):
        return None
    note = ""
    if base.random_hole:
        hole = tuple(float(h) for h in FIXED_HOLE)
        note = f"this environment draws a new hole each episode; the maps show it at ({hole[0]:g}, {hole[1]:g})"
    else:
        base.reset(seed=0)
        hole = tuple(float(h) for h in base.hole_pos)
    return {"polar": bool(base.polar), "past_flag": bool(base.past_obstacle_flag), "hole": hole, "note": note}


def encode_gif(frames: list[np.ndarray], fps: int) -> tuple[bytes, bytes, tuple[int, int]]:
    """An animated GIF of ``frames`` and a PNG of the last one (RobotNav: the whole path), scaled
    so that the longest side is at most ``FRAME_SIDE``; and their size."""
    from PIL import Image

    first = np.asarray(frames[0])
    height, width = first.shape[:2]
    scale = min(1.0, FRAME_SIDE / max(height, width))
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    images = []
    for frame in frames:
        image = Image.fromarray(np.asarray(frame, dtype=np.uint8))
        images.append(image if image.size == size else image.resize(size, Image.Resampling.LANCZOS))
    buffer = io.BytesIO()
    # The last frame (RobotNav: the whole path) stays up a while before the loop starts again.
    durations = [int(1000 / fps)] * (len(images) - 1) + [1500]
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=durations, loop=0)
    last = io.BytesIO()
    images[-1].save(last, format="PNG")
    return buffer.getvalue(), last.getvalue(), size
