import shutil

import pytest

from labkit.core.options import RunOptions

QUIET = RunOptions(seqs=["03"], workers=1, progress=False)


@pytest.fixture(scope="session")
def masked(tmp_path_factory, mini):
    """The mini dataset with truth calibration and poses, sequence 03 aligned and masked."""
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import mask_dataset

    ds = tmp_path_factory.mktemp("export") / "CITY"
    shutil.copytree(mini, ds)
    shutil.copy(ds / "truth" / "calib.yaml", ds / "calib.yaml")
    for s in ("00", "01", "02", "03"):
        for f in ("poses.csv", "poses_lwir.csv"):
            shutil.copy(ds / "truth" / s / f, ds / s / f)
    align_dataset(ds, run=QUIET)
    mask_dataset(ds, run=QUIET)
    return ds
