import pytest

from labkit.core.options import RunOptions

QUIET = RunOptions(seqs=["03"], workers=1, progress=False)


@pytest.fixture(scope="session")
def masked(mini_masked):
    """The mini dataset with truth calibration and poses, aligned and masked (the tests
    export sequence 03)."""
    return mini_masked
