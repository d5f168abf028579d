"""The ``cqi`` command: its parser and the one place where errors become messages.

Every failure the user can fix (bad flags, bad hyperparameters, unknown environments, malformed
policy files, unusable output paths) is printed as one line on stderr with exit code 2; Ctrl-C
anywhere prints ``cqi: interrupted`` and exits with 130 (the console script, ``cqi_cli.main``,
guards the imports too).
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Sequence

from cqi.cli.common import OneLineParser, UsageError
from cqi.cli.experiment_commands import add_commands as add_experiment_commands
from cqi.cli.policy_commands import add_commands as add_policy_commands
from cqi.cli.run_commands import add_commands as add_run_commands
from cqi.cli.studio_command import add_commands as add_studio_commands
from cqi.cli.tailor_commands import add_commands as add_tailor_commands
from cqi.errors import PolicyFormatError
from cqi.experiments.store import StoreError
from cqi.version import __version__


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog="cqi", description="Interpretable decision-tree policies by reinforcement learning.")
    parser.add_argument("--version", action="version", version=f"cqi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    add_run_commands(sub)
    add_experiment_commands(sub)
    add_policy_commands(sub)
    add_tailor_commands(sub)
    add_studio_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as e:  # --help, --version, or a usage error argparse has printed
            return e.code if isinstance(e.code, int) else 2
        return int(args.run(args))
    except (UsageError, PolicyFormatError, ValueError, OSError, ImportError, StoreError) as e:
        if ctrl_c_pressed():
            return interrupted()
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"cqi: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return interrupted()
    except Exception:
        if ctrl_c_pressed():  # an error the Ctrl-C caused: one landing inside numba's compiler can
            return interrupted()  # leave it unable to finish ("no compiled object yet")
        raise


def ctrl_c_pressed() -> bool:
    """Whether Ctrl-C has been pressed during this command (known when the console script's guard runs)."""
    launcher = sys.modules.get("cqi_cli")
    return launcher is not None and launcher.interrupt_pressed()


def interrupted() -> int:
    """``cqi: interrupted`` on stderr, exit code 130, nothing else (no traceback, even from a
    second Ctrl-C while this prints)."""
    launcher = sys.modules.get("cqi_cli")  # the console script's guard, when it runs (see cqi_cli)
    if launcher is not None:
        launcher.interrupt_taken()
    with contextlib.suppress(KeyboardInterrupt, OSError):
        print("cqi: interrupted", file=sys.stderr, flush=True)
    return 130


def run_and_exit() -> None:
    """Run ``main`` and exit with its code; a closed stdout (``cqi show | head``) ends quietly."""
    with contextlib.suppress(ImportError):  # (python -m cqi: the console script's guard too)
        import cqi_cli

        cqi_cli.install_interrupt_guard()
    try:
        code = main()
        sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        code = 1
    if code == 130:
        # Interrupted: the command's own clean-up has run (temporary files removed, workers
        # stopped); skip the interpreter's teardown, which a Ctrl-C landing inside numba's
        # machinery can leave unable to finish (seen: a crash at exit, 1 run in 6).
        with contextlib.suppress(OSError, ValueError):
            sys.stdout.flush()
        os._exit(130)
    sys.exit(code)
