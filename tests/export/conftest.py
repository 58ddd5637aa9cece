import pytest

from labkit.core.options import RunOptions
from tests.conftest import masked_copy

QUIET = RunOptions(seqs=["03"], workers=1, progress=False)


@pytest.fixture(scope="session")
def masked(tmp_path_factory, mini):
    """The mini dataset with truth calibration and poses, sequence 03 aligned and masked."""
    return masked_copy(mini, tmp_path_factory.mktemp("export") / "CITY", ["03"])
