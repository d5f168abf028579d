"""Holding Ctrl-C back while something must not be cut short (processes starting, a folder
of files being swapped in), and ignoring it while cleaning up after one.

Standard library only: :mod:`cqi.files` and the experiment runners use it.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def sigint_blocked() -> Iterator[None]:
    """A Ctrl-C inside this block is held back until the block ends, then given to the handler
    it was held from (Python's own raises ``KeyboardInterrupt``): what the block does is done
    whole. Processes started inside it begin with SIGINT blocked (a child inherits its parent
    thread's signal mask) until :func:`cqi.core.processes.worker_setup` ignores it. The
    handler is swapped too, not only the mask, because Python runs its handler in the main
    thread whatever the mask (another thread takes the signal), and the console script's guard
    repeats a Ctrl-C with ``_thread.interrupt_main``, which no mask stops: raised halfway through
    a process start, it would close the pipe a child is reading its start-up data from (a
    traceback in the child); halfway through a swap of files, it would leave half of them. An
    ignored SIGINT stays ignored. A no-op without POSIX masks; outside the main thread only the
    mask applies."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    caught: list[int] = []
    previous = signal.getsignal(signal.SIGINT)
    hold = threading.current_thread() is threading.main_thread() and callable(previous)  # else ignored/default
    if hold:
        signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if hold:
            signal.signal(signal.SIGINT, previous)
    if caught:
        previous(signal.SIGINT, None)  # the handler it was held from (Python's: KeyboardInterrupt)


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """This process ignores SIGINT inside the block (a second Ctrl-C while cleaning up after the
    first one); a no-op outside the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handler)
