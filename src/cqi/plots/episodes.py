"""Recording one episode of a policy as pictures: an animated GIF or a PNG."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.seeding import EVAL_ENV, EVAL_EXPLORE, env_seed, stream
from cqi.files import atomic_output
from cqi.training.evaluation import policy_actor


@dataclass
class PicturedEpisode:
    """One recorded episode: its frames (the reset's, then one per step), reward, success (None
    when the environment does not say) and whether it ``ended`` (terminated or truncated by the
    environment) rather than being stopped at the recording's ``max_steps``."""

    frames: list[np.ndarray]
    reward: float
    success: bool | None
    ended: bool

    @property
    def steps(self) -> int:
        return len(self.frames) - 1


def play_episode(
    policy: Any, env_id: str, *, seed: int = 0, epsilon: float = 0.0, max_steps: int = 200, **env_kwargs: Any
) -> PicturedEpisode:
    """Frames of one episode (``render_mode="rgb_array"``), its reward, success and whether it
    ended within ``max_steps``.

    The episode is the first one ``cqi.evaluate(policy, env, seed=seed, epsilon=epsilon)``
    plays: the same reset seed and exploration draws (:mod:`cqi.core.seeding`). Stops after
    ``max_steps`` steps so that a looping policy still gives a picture.
    """
    # Environments drawn with pygame (CartPole, ...) need no screen or sound for rgb_array frames.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    env = gym.make(env_id, render_mode="rgb_array", **env_kwargs)
    rng = stream(seed, EVAL_EXPLORE)
    act = policy_actor(policy, env.action_space)
    obs, _ = env.reset(seed=env_seed(seed, EVAL_ENV))
    frames = [rendered(env, env_id)]
    total, success, ended = 0.0, None, False
    for _ in range(max_steps):
        obs, reward, terminated, truncated, info = env.step(act(obs, epsilon, rng.random()))
        total += float(reward)
        frames.append(rendered(env, env_id))
        if terminated or truncated:
            success = None if info.get("is_success") is None else bool(info["is_success"])
            ended = True
            break
    env.close()
    return PicturedEpisode(frames, total, success, ended)


def rendered(env: gym.Env, env_id: str) -> np.ndarray:
    """The environment's frame, checked: a ValueError (saying why there is no picture) when it
    cannot render or gives something that is not an image."""
    try:
        frame = env.render()
    except NotImplementedError:
        raise ValueError(f"{env_id} does not draw itself (its render() is not implemented)") from None
    image = np.asarray(frame) if frame is not None else None
    if image is None or image.ndim != 3 or image.shape[2] not in (3, 4) or image.dtype.kind not in "uif":
        raise ValueError(f"{env_id}'s render() in rgb_array mode gave {type(frame).__name__}, not an image")
    return image


def record_episode(
    policy: Any, env_id: str, *, seed: int = 0, epsilon: float = 0.0, max_steps: int = 200, **env_kwargs: Any
) -> tuple[list[np.ndarray], float, bool | None]:
    """:func:`play_episode`'s frames, reward and success (whether it succeeded: None when the
    environment does not say, no ``info["is_success"]``)."""
    episode = play_episode(policy, env_id, seed=seed, epsilon=epsilon, max_steps=max_steps, **env_kwargs)
    return episode.frames, episode.reward, episode.success


def save_frames(frames: list[np.ndarray], path: str | os.PathLike[str], fps: int = 8) -> Path:
    """``.gif``: the episode animated. ``.png``: its last frame (RobotNav draws the whole path)."""
    from PIL import Image

    out = Path(path)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".png"):
        raise ValueError(f"cannot save frames as {out.suffix or 'no suffix'!r}; use .gif or .png")
    with atomic_output(out) as handle:
        if suffix == ".gif":
            images[0].save(
                handle, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
            )
        else:
            images[-1].save(handle, format="PNG")
    return out
