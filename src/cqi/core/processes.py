"""Worker processes that a Ctrl-C cannot break: how every pool of the package starts and stops.

Workers are started with SIGINT blocked (:func:`sigint_blocked`) and ignore it from their first
line on (:func:`worker_setup`), so the terminal's Ctrl-C, which goes to every process of the
foreground group, acts on the driver alone; the driver then ends the pool (:func:`stop_pool`).
A driver killed outright cannot: its workers end themselves when they see it gone
(:func:`watch_parent`).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from multiprocessing.reduction import ForkingPickler
from typing import Any

from cqi.errors import first_line
from cqi.interrupts import sigint_blocked, sigint_ignored

__all__ = ["process_pool", "run_jobs", "sigint_blocked", "sigint_ignored", "stop_pool", "without_main", "worker_setup"]


def worker_setup() -> None:
    """A local worker's start. SIGINT, blocked since the worker was spawned (see
    :func:`sigint_blocked`), is ignored for good, and a Ctrl-C that came meanwhile is dropped.
    Progress bars share a thread lock, not tqdm's default multiprocessing lock: a named semaphore
    that a worker terminated at Ctrl-C would leave registered (the resource tracker would warn
    about it at exit)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    import tqdm

    tqdm.tqdm.set_lock(threading.RLock())
    watch_parent(os.getppid())


def watch_parent(parent: int, every: float = 0.5) -> None:
    """End this process (by a SIGTERM to itself, which a worker's own handler may act on) once
    ``parent`` is no longer its parent: a driver killed by SIGTERM or SIGKILL runs no cleanup, and
    its workers would otherwise stay behind, finishing jobs nobody waits for or idle for good."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="cqi-parent-watch", daemon=True).start()


def stop_pool(pool: cf.ProcessPoolExecutor) -> None:
    """End a pool now: terminate its workers (their trials stay pending) and wait for its
    threads. Futures are not cancelled: the pool's manager thread marks them broken, which a
    cancelled future would refuse (``InvalidStateError``)."""
    with sigint_ignored():
        for process in list((pool._processes or {}).values()):  # no public way to reach the workers
            with contextlib.suppress(OSError, AttributeError):
                process.terminate()
        pool.shutdown(wait=True)


@contextlib.contextmanager
def without_main(payload: Any) -> Iterator[None]:
    """Start spawned processes inside this block without running the caller's script in them, when
    ``payload`` (what the processes will be sent) refers to nothing defined there.

    A spawned process imports the parent's ``__main__`` to find what it is sent; a script that
    calls ``cqi.train`` at its top level, without ``if __name__ == "__main__":``, would then train
    again in every worker (Python refuses, and the pool breaks). cqi's workers run cqi's own
    functions: unless the payload pickles a reference to ``__main__`` (an environment class
    defined in the script, say), the script is hidden from them while they start."""
    import pickle

    main = sys.modules.get("__main__")
    try:
        needs_main = b"__main__" in pickle.dumps(payload)
    except Exception:  # not picklable here: the pool will say so itself
        needs_main = True
    if main is None or needs_main:
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None
    try:
        yield
    finally:
        main.__dict__.update(saved)
        if "__spec__" not in saved:
            del main.__spec__


def process_pool(
    workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()
) -> cf.ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes, each set up by :func:`worker_setup` and then
    ``initializer(*initargs)``; its processes start at the first submit, which must happen inside
    :func:`sigint_blocked`."""
    context = multiprocessing.get_context("spawn")
    return cf.ProcessPoolExecutor(
        workers, mp_context=context, initializer=_setup_then, initargs=(initializer, initargs)
    )


def _setup_then(initializer: Callable[..., None] | None, initargs: tuple) -> None:
    worker_setup()
    if initializer is not None:
        initializer(*initargs)


def run_jobs(fn: Callable[..., Any], jobs: list[tuple], workers: int, ray: str | None = None) -> list[Any]:
    """``[fn(*job) for job in jobs]``, the jobs run at once in ``workers`` spawned processes (or as
    Ray tasks on the cluster at ``ray``: an address, "auto", or "local" to start one), results in
    the jobs' order; the first error raised by a job is raised here, and a Ctrl-C ends the
    workers."""
    if ray is not None:
        return run_on_ray(fn, jobs, ray)
    if workers <= 1 or len(jobs) <= 1:
        return [fn(*job) for job in jobs]
    check_picklable((fn, jobs[0]), "the work")
    pool = process_pool(min(workers, len(jobs)))
    try:
        with sigint_blocked(), without_main((fn, jobs)):  # the workers start at the first submits
            futures = [pool.submit(fn, *job) for job in jobs]
        results = [f.result() for f in futures]
    except BaseException:
        stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return results


def check_picklable(obj: Any, what: str) -> None:
    """A ValueError that says what to do when ``obj`` cannot be sent to a worker process (an
    environment registered with a lambda or a local class as its entry point, most often)."""
    try:
        ForkingPickler.dumps(obj)
    except Exception as e:  # PicklingError, or AttributeError / TypeError for local objects
        raise ValueError(
            f"cannot send {what} to worker processes ({type(e).__name__}: {first_line(e)}); register the environment "
            "with an importable entry point ('module:Class', not a lambda or a local class), or run in one process "
            "(workers=1, --workers 1)"
        ) from None


def run_on_ray(fn: Callable[..., Any], jobs: list[tuple], address: str) -> list[Any]:
    """:func:`run_jobs` on a Ray cluster (``pip install 'cqi[ray]'``)."""
    try:
        import ray
    except ImportError:
        raise ImportError("--ray needs Ray: pip install 'cqi[ray]'") from None
    if not ray.is_initialized():
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
            first = first_line(e)
            raise ValueError(f"--ray {address}: cannot start or reach a Ray cluster ({first})") from None
    remote = ray.remote(num_cpus=1)(fn)
    return ray.get([remote.remote(*job) for job in jobs])
