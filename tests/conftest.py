import os
from contextlib import contextmanager
from pathlib import Path

import pytest

EVERY_CORE: set[int] | None = None  # a test process's cores before it was held to one
if os.environ.get("PYTEST_XDIST_WORKER"):
    # Test processes side by side share the cores: torch's OpenMP threads would spin against
    # each other and take CPU time from the other process.  Set before torch is imported.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # Each test process on a core of its own: the steps' default pools (every core the
    # process may run on) are then one worker, this process, instead of processes that
    # start a renderer each only to share the cores that the other test process is using.
    _cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(_cores) > 1:
        _worker = int(os.environ["PYTEST_XDIST_WORKER"].removeprefix("gw"))
        os.sched_setaffinity(0, {_cores[_worker % len(_cores)]})
        EVERY_CORE = set(_cores)

from tests.cli_runner import run_cli  # noqa: E402, F401  (the tests import it from here)


@contextmanager
def every_core():
    """This test process on every core it was given for a while (its pools too): while it
    makes what the other test processes wait for, their cores are idle."""
    if EVERY_CORE is None:
        yield
        return
    own = os.sched_getaffinity(0)
    os.sched_setaffinity(0, EVERY_CORE)
    try:
        yield
    finally:
        os.sched_setaffinity(0, own)


ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
TEST_DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session", autouse=True)
def command_server():
    """The commands' forkserver (tests/cli_runner.py), started before any fixture's frame
    pool would start the process's one server with only that pool's module imported.  It
    may use every core, as the pools' workers it forks may (a forked command is held to
    its caller's core by cli_runner)."""
    from multiprocessing import forkserver

    with every_core():
        forkserver.ensure_running()


@pytest.fixture(scope="session", autouse=True)
def detection_cache_folder(tmp_path_factory):
    """The board detections' cache (calib/detection_cache.py) in this test session's own
    folder, shared by its test processes: never the user's, and never one kept from another
    version of the code."""
    folder = _session_folder(tmp_path_factory) / "labkit-cache"
    os.environ["LABKIT_CACHE"] = str(folder)
    return folder


def _session_folder(tmp_path_factory) -> Path:
    """The folder that this test session's processes share: pytest-xdist's workers share
    their base temporary folder's parent."""
    root = tmp_path_factory.getbasetemp()
    return root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root


@pytest.fixture(scope="session")
def jason1():
    from labkit.core.cad import load_cad

    return load_cad("jason1.obj")


def made_once(tmp_path_factory, name: str, make) -> Path:
    """``make(folder)``'s result (a path in ``folder``), made once per test session however
    many test processes ask for it.  pytest-xdist's workers share their base temporary
    folder's parent: the first to ask makes it there, under a lock, and the others wait and
    reuse it instead of making their own on the same cores; the maker has every core
    meanwhile.  A worker that dies while making
    it leaves no ``.made`` mark, and the next one starts again."""
    import shutil

    from filelock import FileLock

    root = _session_folder(tmp_path_factory)
    folder, mark = root / f"shared-{name}", root / f"shared-{name}.made"
    with FileLock(f"{folder}.lock"):
        if not mark.is_file():
            shutil.rmtree(folder, ignore_errors=True)
            with every_core():
                made = Path(make(folder))
            mark.write_text(str(made.relative_to(folder)))
        return folder / mark.read_text()


@pytest.fixture(scope="session")
def mini(tmp_path_factory):
    """The simulator's mini dataset (seed 3), made once per test session.  Tests only read
    it; a test that writes products works on a copy (``mini_copy``)."""
    from labkit.core.options import RunOptions
    from labkit.sim.synth import SynthOptions, synthesize

    return made_once(tmp_path_factory, "mini", lambda folder: synthesize(
        folder, SynthOptions(preset="mini", seed=3),
        run=RunOptions(workers=2, progress=False)).dataset)


def with_truth_products(ds: Path) -> Path:
    """Put the simulator's exact calibration and poses where calibrate and ingest write
    theirs (calib.yaml, SS/poses.csv, SS/poses_lwir.csv)."""
    import shutil

    shutil.copy(ds / "truth" / "calib.yaml", ds / "calib.yaml")
    for s in ("00", "01", "02", "03"):
        for f in ("poses.csv", "poses_lwir.csv"):
            shutil.copy(ds / "truth" / s / f, ds / s / f)
    return ds


def masked_copy(mini: Path, dst: Path, seqs: list[str] | None = None) -> Path:
    """A copy of the mini dataset with the truth products, aligned and masked (``seqs``:
    only these sequences)."""
    import shutil

    from labkit.core.options import RunOptions
    from labkit.imaging.align import align_dataset
    from labkit.imaging.mask import mask_dataset

    ds = with_truth_products(Path(shutil.copytree(mini, dst)))
    run = RunOptions(seqs=seqs, workers=1, progress=False)
    align_dataset(ds, run=run)
    mask_dataset(ds, run=run)
    return ds


@pytest.fixture(scope="session")
def mini_masked(mini, tmp_path_factory):
    """The mini dataset with the truth products, aligned and masked with the default
    options, made once per test session.  Tests only read it; a test that writes works on a
    copy (``shutil.copytree``)."""
    return made_once(tmp_path_factory, "masked",
                     lambda folder: masked_copy(mini, folder / "CITY"))


@pytest.fixture(scope="session")
def mini_ingested(mini, tmp_path_factory):
    """The mini dataset calibrated and ingested with the default options (calib.yaml,
    calib_report.json, SS/poses*.csv), made once per test session.  Tests only read it; a
    test that writes works on a copy."""
    import shutil

    from calib.pipeline import calibrate_dataset
    from labkit.core.options import RunOptions
    from labkit.mocap.ingest import ingest

    def make(folder):
        ds = Path(shutil.copytree(mini, folder / "CITY"))
        calibrate_dataset(ds, run=RunOptions(progress=False))
        ingest(ds, run=RunOptions(progress=False))
        return ds

    return made_once(tmp_path_factory, "ingested", make)


@pytest.fixture(scope="session")
def mini_truth_ingested(mini, tmp_path_factory):
    """The mini dataset ingested (SS/poses*.csv, ingest_report.json) on the simulator's
    exact calib.yaml, so that what comes after ingest is scored on its own, made once per
    test session; ingest's summary is in ``ingest.txt`` beside it.  Tests only read it; a
    test that writes works on a copy (``ingested_on_truth``)."""
    import shutil

    from labkit.core.options import RunOptions
    from labkit.mocap.ingest import ingest

    def make(folder):
        ds = Path(shutil.copytree(mini, folder / "CITY"))
        shutil.copy(ds / "truth" / "calib.yaml", ds / "calib.yaml")
        (folder / "ingest.txt").write_text(ingest(ds, run=RunOptions(progress=False)).summary())
        return ds

    return made_once(tmp_path_factory, "truth-ingested", make)


@pytest.fixture
def ingested_on_truth(mini_truth_ingested, tmp_path):
    import shutil

    return Path(shutil.copytree(mini_truth_ingested, tmp_path / "CITY"))


@pytest.fixture
def mini_copy(mini, tmp_path):
    import shutil

    return Path(shutil.copytree(mini, tmp_path / "CITY"))


# Fixtures that synthesize the mini capture (or train on it): a test that uses one is in the
# integration tier, the rest is the fast tier (`pytest -m "not integration"`).
INTEGRATION_FIXTURES = {"mini", "mini_copy", "mini_masked", "mini_ingested", "trainable",
                        "masked", "mini_truth_ingested", "ingested_on_truth"}


def pytest_collection_finish(session):
    """Before the commands' server starts (``command_server``): a session that runs the
    integration tier runs steps in it, so it preloads their modules."""
    if any(item.get_closest_marker("integration") for item in session.items):
        from tests import cli_runner

        cli_runner.preload_steps()


def pytest_collection_modifyitems(items):
    for item in items:
        if INTEGRATION_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.integration)
    # The integration tier first (a stable sort: each module's tests keep their order): with
    # the short tests last, pytest-xdist's workers end their queues together instead of one
    # finishing a long test while the other waits.  Its first test makes the mini capture,
    # and the tests that need no shared capture come next: pytest-xdist hands out the first
    # tests in turn, so the other worker runs those meanwhile instead of waiting for it.
    def uses_shared(item):
        return bool(INTEGRATION_FIXTURES & set(getattr(item, "fixturenames", ())))

    first = next((i for i, item in enumerate(items) if uses_shared(item)), None)
    order = {id(item): (item.get_closest_marker("integration") is None, i != first,
                        uses_shared(item)) for i, item in enumerate(items)}
    items.sort(key=lambda item: order[id(item)])


from hypothesis import settings  # noqa: E402

# CI machines are small and shared: no per-example deadlines (no test asserts a duration).
settings.register_profile("ci", deadline=None, max_examples=60)
settings.load_profile("ci")
