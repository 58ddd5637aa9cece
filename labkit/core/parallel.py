"""A process pool for per-frame work that needs per-process state (an OpenGL renderer).

Workers are forked from multiprocessing's forkserver (a GL context must not be inherited
through fork, and the server has none: it is a fresh interpreter that has only imported
``init``'s module) and run ``init(config)`` once; tasks then run in any order.  Against
``spawn``, each worker no longer imports numpy, OpenCV, scipy and trimesh for itself: the
server did once, for every pool of the process.  A :class:`FramePool` keeps its workers
for any number of task lists (every sequence of a step, every round of a solve), since a
worker's start (imports, a GL context, the CAD) costs as much as many frames.  With one
worker everything runs in this process, which is also what tests and debuggers like.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable

from tqdm import tqdm


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity (a batch job's share of a node,
    a ``taskset``), which ``os.cpu_count()`` does not see; at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity on this platform (macOS, Windows)
        return os.cpu_count() or 1


class FramePool:
    """``with FramePool(init, config, workers, close) as pool: pool.map(work, tasks)``.

    workers: processes (None: every core it may run on, :func:`available_cores`), no more
    than ``most_tasks`` (the longest task list it will get, where known); ``close`` frees the
    in-process state when there is one worker; the pool's state is gone after the
    ``with``."""

    def __init__(self, init: Callable[[dict], None], config: dict, workers: int | None = None,
                 close: Callable[[], None] | None = None, most_tasks: int | None = None):
        workers = workers or available_cores()
        self.workers = max(1, workers if most_tasks is None else min(workers, most_tasks))
        self._init, self._config, self._close = init, config, close
        self._pool, self._started = None, False

    def __enter__(self) -> FramePool:
        return self

    def _start(self) -> None:
        """Start the workers (or init this process) on the first task list, inside the
        caller's work: a Ctrl-C while they start is the step's, as one while they run."""
        if self.workers == 1:
            self._init(self._config)
        else:
            ctx = mp.get_context("forkserver")
            # Read when the process's server starts, at its first pool; a server already
            # running (another step's, or a test runner's) keeps what it imported.
            ctx.set_forkserver_preload([self._init.__module__])
            self._pool = ctx.Pool(self.workers, self._init, (self._config,))
        self._started = True

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
        elif self._started and self._close is not None:
            self._close()

    def map(self, work: Callable, tasks: list, desc: str = "frames", unit: str = "frame",
            progress: bool = True) -> list:
        """``work(task)`` for every task; the results in task order."""
        if not self._started:
            self._start()
        results: list = [None] * len(tasks)
        with tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress) as bar:
            if self._pool is None:
                for i, t in enumerate(tasks):
                    results[i] = work(t)
                    bar.update()
            else:
                for i, r in self._pool.imap_unordered(_call, _tag(work, tasks), 4):
                    results[i] = r
                    bar.update()
        return results


def run_frames(init: Callable[[dict], None], work: Callable, tasks: list, config: dict,
               workers: int | None = None, desc: str = "frames", unit: str = "frame",
               progress: bool = True, close: Callable[[], None] | None = None) -> list:
    """One task list on a pool of its own; see :class:`FramePool`."""
    with FramePool(init, config, workers, close, len(tasks)) as pool:
        return pool.map(work, tasks, desc, unit, progress)


def _tag(work, tasks: Iterable):
    return ((i, work, t) for i, t in enumerate(tasks))


def _call(item):
    i, work, task = item
    return i, work(task)
