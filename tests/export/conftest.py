import pytest

from labkit.core.options import RunOptions
from tests.conftest import made_once, masked_copy

QUIET = RunOptions(seqs=["03"], workers=1, progress=False)


@pytest.fixture(scope="session")
def masked(tmp_path_factory, mini):
    """The mini dataset with truth calibration and poses, sequence 03 aligned and masked."""
    return made_once(tmp_path_factory, "masked03",
                     lambda folder: masked_copy(mini, folder / "CITY", ["03"]))
