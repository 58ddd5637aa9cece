"""Training batches: the same with 0 or 2 workers; memory-mapped frames travel as file names;
the ranks' parts are disjoint and cover every frame."""

import pickle

import numpy as np
import pytest

from chinet.data import Sequence
from chinet.loader import AugmentedFrames, Batches, plan, shard

AUGMENT = {"zoom": 0.3, "brightness": 0.2, "contrast": 0.2, "blur_p": 0.3, "noise": 0.02,
           "dropout_p": 0.01, "rot_deg": 2.0}


@pytest.fixture
def frames(tmp_path):
    """AugmentedFrames over one 12-frame sequence whose images are memmaps."""
    rng = np.random.default_rng(1)
    n, H, W = 12, 20, 30
    rgb = np.lib.format.open_memmap(tmp_path / "rgb.npy", "w+", np.uint8, (n, H, W, 3))
    lwir = np.lib.format.open_memmap(tmp_path / "lwir.npy", "w+", np.uint16, (n, H, W))
    rgb[:] = rng.integers(0, 256, rgb.shape)
    lwir[:] = rng.integers(4000, 8000, lwir.shape)
    rgb.flush()
    lwir.flush()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 2, 3] = np.linspace(2, 4, n)
    seq = Sequence("00", np.load(tmp_path / "rgb.npy", mmap_mode="r"),
                   np.load(tmp_path / "lwir.npy", mmap_mode="r"), T, np.arange(n) / 10.0,
                   np.ones(n, bool), np.ones(n, bool))
    K = np.array([[30.0, 0, 15], [0, 30, 10], [0, 0, 1]])
    return AugmentedFrames([seq], K, AUGMENT, "rgbt", (6000.0, 2000.0))


@pytest.mark.integration
def test_batches_are_the_same_with_and_without_workers(frames):
    rng = np.random.default_rng(5)
    planned = [plan([(0, int(i)) for i in rng.integers(0, 12, 4)], rng, aug=True)
               for _ in range(5)]
    here = list(Batches(frames, workers=0)(planned))
    two_workers = Batches(frames, workers=2)
    two = list(two_workers(planned))
    again = list(two_workers(planned[::-1]))  # a second pass through the same workers
    two_workers.close()
    assert len(here) == len(two) == len(again) == 5
    assert np.array_equal(again[0][0].numpy(), two[-1][0].numpy())
    for (xa, Ta), (xb, Tb) in zip(here, two, strict=True):
        assert xa.shape == (4, 1, 4, 20, 30)
        assert np.array_equal(xa.numpy(), xb.numpy())
        np.testing.assert_array_equal(Ta, Tb)
    # The augmentation did something, and the unaugmented item is the frame itself.
    clean = frames.batch(plan([(0, 3)], None, aug=False, seeds=[(0,)]))[0]
    assert np.array_equal(clean[0, 0, :3].numpy(), frames.seqs[0].rgb[3].transpose(2, 0, 1)
                          / np.float32(255.0))
    assert not np.array_equal(here[0][0][0, 0].numpy(), clean[0, 0].numpy())


def test_memory_mapped_frames_pickle_as_their_file_names(frames):
    blob = pickle.dumps(frames)
    assert len(blob) < 10_000  # the frames themselves are 12 x 20 x 30 x 5 bytes
    back = pickle.loads(blob)
    assert isinstance(back.seqs[0].rgb, np.memmap)
    np.testing.assert_array_equal(back.seqs[0].lwir, frames.seqs[0].lwir)


@pytest.mark.parametrize("n, world", [(10, 1), (10, 3), (1000, 4), (3, 2)])
def test_the_ranks_parts_are_disjoint_and_cover_every_frame(n, world):
    parts = [shard(n, world, r) for r in range(world)]
    covered = np.concatenate([np.arange(a, b) for a, b in parts])
    np.testing.assert_array_equal(covered, np.arange(n))
    sizes = [b - a for a, b in parts]
    assert max(sizes) - min(sizes) <= 1
