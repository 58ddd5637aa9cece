"""labkit.core.parallel: the steps' process pools."""

import os

import pytest

from labkit.core.parallel import FramePool, available_cores


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="no CPU affinity here")
def test_default_workers_are_the_cores_the_process_may_use():
    """A process held to some cores (a batch job's share, taskset) gets that many workers
    by default, not the machine's count."""
    before = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(before)})
        assert available_cores() == 1
        assert FramePool(print, {}).workers == 1
    finally:
        os.sched_setaffinity(0, before)
    assert available_cores() == len(before)
    assert FramePool(print, {}, most_tasks=1).workers == 1
