"""The ``cqi`` command: its parser and the one place where errors become messages.

Every failure the user can fix (bad flags, bad hyperparameters, unknown environments, malformed
policy files, unusable output paths) is printed as one line on stderr with exit code 2; Ctrl-C
anywhere prints ``cqi: interrupted`` and exits with 130 (the console script, ``cqi_cli.main``,
guards the imports too).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from collections.abc import Sequence

from cqi.cli.basics import OneLineParser, UsageError
from cqi.errors import PolicyFormatError
from cqi.version import __version__

# The modules that register the subcommands, in the order --help lists them. A command names only
# its own module (so that ``cqi show`` does not import the training stack); anything else (no
# command, --help, a mistyped one) builds the whole parser.
COMMAND_MODULES = (
    ("cqi.cli.run_commands", ("train", "eval", "render")),
    ("cqi.cli.experiment_commands", ("sweep", "reproduce", "results", "tune")),
    ("cqi.cli.policy_commands", ("show", "edit")),
    ("cqi.cli.tailor_commands", ("refine", "distill")),
    ("cqi.cli.studio_command", ("studio",)),
)


def build_parser(command: str | None = None) -> OneLineParser:
    """The ``cqi`` parser: with every subcommand, or with only the module that registers
    ``command`` when it is one."""
    parser = OneLineParser(prog="cqi", description="Interpretable decision-tree policies by reinforcement learning.")
    parser.add_argument("--version", action="version", version=f"cqi {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    own = [module for module, commands in COMMAND_MODULES if command in commands]
    for module in own or [module for module, _ in COMMAND_MODULES]:
        importlib.import_module(module).add_commands(sub)
    return parser


def user_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that are the user's to fix, printed as one line: the store's own only when
    a command has loaded it (else none can have been raised)."""
    errors: tuple[type[BaseException], ...] = (UsageError, PolicyFormatError, ValueError, OSError, ImportError)
    store = sys.modules.get("cqi.experiments.store")
    return (*errors, store.StoreError) if store is not None else errors


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        try:
            parser = build_parser(argv[0]) if argv else build_parser()
            args = parser.parse_args(argv)
        except SystemExit as e:  # --help, --version, or a usage error argparse has printed
            return e.code if isinstance(e.code, int) else 2
        return int(args.run(args))
    except KeyboardInterrupt:
        return interrupted()
    except Exception as e:
        if ctrl_c_pressed():  # an error the Ctrl-C caused: one landing inside numba's compiler can
            return interrupted()  # leave it unable to finish ("no compiled object yet")
        if not isinstance(e, user_errors()):
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"cqi: error: {message}", file=sys.stderr)
        return 2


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
