"""Pictures of the RobotNav world: headless RGB frames with numpy, a pygame window on request."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np

from cqi.envs.robotnav import GOAL_RADIUS, GOAL_X, GOAL_Y, HOLE_RADIUS, WORLD

SIZE = 400  # pixels per side
BACKGROUND = (245, 245, 240)
GOAL_COLOUR = (60, 170, 80)
HOLE_COLOUR = (40, 40, 45)
PATH_COLOUR = (70, 110, 220)
AGENT_COLOUR = (220, 60, 50)
BORDER_COLOUR = (120, 120, 120)


@cache
def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """World coordinates of the pixel centres; row 0 is the top (y = 10)."""
    centres = (np.arange(size) + 0.5) * WORLD / size
    return np.meshgrid(centres, centres[::-1])


def _disc(frame: np.ndarray, cx: float, cy: float, r: float, colour: tuple[int, int, int]) -> None:
    xs, ys = _grid(frame.shape[0])
    frame[(xs - cx) ** 2 + (ys - cy) ** 2 <= r * r] = colour


def draw_world(hole: Sequence[float], trail: Sequence[tuple[float, float]], size: int = SIZE) -> np.ndarray:
    """An RGB frame (``size x size x 3``, uint8): goal, hole, the path so far and the agent."""
    frame = np.empty((size, size, 3), dtype=np.uint8)
    frame[:] = BACKGROUND
    _disc(frame, GOAL_X, GOAL_Y, GOAL_RADIUS, GOAL_COLOUR)
    _disc(frame, float(hole[0]), float(hole[1]), HOLE_RADIUS, HOLE_COLOUR)
    scale = size / WORLD
    for (x0, y0), (x1, y1) in itertools.pairwise(trail):
        for t in np.linspace(0.0, 1.0, max(2, int(scale * np.hypot(x1 - x0, y1 - y0)))):
            px = int((x0 + t * (x1 - x0)) * scale)
            py = int((WORLD - (y0 + t * (y1 - y0))) * scale)
            frame[max(py - 1, 0) : py + 2, max(px - 1, 0) : px + 2] = PATH_COLOUR
    if trail:
        x, y = trail[-1]
        _disc(frame, min(max(x, 0.0), WORLD), min(max(y, 0.0), WORLD), 0.18, AGENT_COLOUR)
    frame[[0, -1], :] = BORDER_COLOUR
    frame[:, [0, -1]] = BORDER_COLOUR
    return frame


def _pygame() -> Any:
    try:
        import pygame
    except ImportError:
        raise ImportError('render_mode="human" needs pygame: pip install "cqi[pygame]"') from None
    return pygame


def show_human(frame: np.ndarray, window: Any, fps: int) -> Any:
    """Show a frame in a pygame window (created on first use); returns the window state."""
    pygame = _pygame()
    if window is None:
        pygame.display.init()
        window = (pygame.display.set_mode(frame.shape[1::-1]), pygame.time.Clock())
    screen, clock = window
    pygame.event.pump()
    screen.blit(pygame.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
    pygame.display.flip()
    clock.tick(fps)
    return window


def close_human(window: Any) -> None:
    pygame = _pygame()
    pygame.display.quit()
