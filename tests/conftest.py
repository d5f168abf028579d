"""Test-wide settings: headless pictures and windows."""

import os

# pygame (render_mode="human", exercised by gymnasium's check_env) and matplotlib, without a screen or sound card.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")
