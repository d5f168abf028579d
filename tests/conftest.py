"""Test-wide settings: headless pictures and windows, and Ctrl-C as Python gives it."""

import os
import signal

# pygame (render_mode="human", exercised by gymnasium's check_env) and matplotlib, without a screen or sound card.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

# A suite started in the background of a shell without job control inherits SIGINT ignored
# (POSIX), and so would every process it starts: the Ctrl-C tests need Python's own handler.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
