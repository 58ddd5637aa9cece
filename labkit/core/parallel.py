"""A process pool for per-frame work that needs per-process state (an OpenGL renderer).

Workers start with ``spawn`` (a GL context must not be inherited through fork) and run
``init(config)`` once; tasks then run in any order.  With one worker everything runs in this
process, which is also what tests and debuggers like.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable

from tqdm import tqdm


def run_frames(init: Callable[[dict], None], work: Callable, tasks: list, config: dict,
               workers: int | None = None, desc: str = "frames", unit: str = "frame",
               progress: bool = True, close: Callable[[], None] | None = None) -> list:
    """Run ``work(task)`` for every task after ``init(config)`` in each worker; returns the
    results in task order.  ``close`` frees the in-process state when workers == 1."""
    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks) or 1))
    bar = tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress)
    results: list = [None] * len(tasks)
    try:
        if workers == 1:
            init(config)
            try:
                for i, t in enumerate(tasks):
                    results[i] = work(t)
                    bar.update()
            finally:
                if close is not None:
                    close()
        else:
            with mp.get_context("spawn").Pool(workers, init, (config,)) as pool:
                for i, r in pool.imap_unordered(_call, _tag(work, tasks), 4):
                    results[i] = r
                    bar.update()
    finally:
        bar.close()
    return results


def _tag(work, tasks: Iterable):
    return ((i, work, t) for i, t in enumerate(tasks))


def _call(item):
    i, work, task = item
    return i, work(task)
