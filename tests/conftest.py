import gc
import math
import os
import shutil
import sys
import tempfile

import jax  # imported first, as it was before apfjax's imports became lazy: this process keeps one CPU device
import numpy as np
import pytest

import apfjax


def pytest_configure(config):
    """One compile cache for the whole test session (this process and every ``apfjax``
    it starts), in a temporary folder: the tests never write to the user's cache, and a
    program compiled once is loaded by the later processes."""
    if "APFJAX_COMPILE_CACHE" not in os.environ:
        folder = tempfile.mkdtemp(prefix="apfjax-test-compile-cache-")
        os.environ["APFJAX_COMPILE_CACHE"] = folder
        config._apfjax_cache = folder


def pytest_collection_finish(session):
    """Everything alive once the tests are collected (the imported libraries, the test
    parameters) is moved out of the garbage collector's reach: each later collection,
    the modules' own (:func:`_release_compiled_programs`) included, then looks at what
    the tests made only (about 0.05 s a collection against 0.2 s)."""
    gc.collect()
    gc.freeze()


def pytest_sessionfinish(session, exitstatus):
    session.config._apfjax_exit = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """Remove the session's compile cache; then, after pytest's summary and everything else,
    end the process with pytest's exit status without the interpreter's teardown, where a
    native library's leftover threads (XLA's, the Rerun SDK's, Ray's) were seen to crash a
    passing session with a segmentation fault. APFJAX_TEST_HARD_EXIT=0 keeps the teardown."""
    folder = getattr(config, "_apfjax_cache", None)
    if folder:
        shutil.rmtree(folder, ignore_errors=True)
    status = getattr(config, "_apfjax_exit", None)
    if status is not None and os.environ.get("APFJAX_TEST_HARD_EXIT", "1") != "0":
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)


# Modules one worker runs: each starts local Ray instances; they read the runs of bundled
# sweeps that the shared_cli fixture makes once a worker (sensitivity, traps).
TOGETHER = {"tests/test_ray_security.py": "tests/test_ray.py", "tests/test_report_browser.py": "tests/test_docs.py",
            "tests/test_sweep.py": "tests/test_docs.py"}


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """With ``-n`` (pytest-xdist), a worker takes whole test modules, so that a module's
    fixtures are set up once, and the modules of :data:`TOGETHER` go to one worker."""
    from xdist.scheduler import LoadScopeScheduling

    class Modules(LoadScopeScheduling):
        def _split_scope(self, nodeid):
            module = nodeid.split("::", 1)[0]
            return TOGETHER.get(module, module)

    return Modules(config, log)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After each test module, drop the programs JAX keeps compiled in this process (a
    later module that needs one again loads it from the session's compile cache): kept for
    the whole session they grew the process by about 200 MB a minute."""
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture(scope="session")
def shared_cli(tmp_path_factory):
    """``shared_cli(*args)``: tests/helpers.cli run from the repository's root once a
    session for each ``args``, ``{out}`` in an argument replaced by a folder of its own:
    (that folder, the finished process). For the long runs that several tests read (a
    test may add to the folder what the command line adds, never change what others read)."""
    from tests.helpers import ROOT, cli

    done = {}

    def run(*args: str):
        if args not in done:
            out = tmp_path_factory.mktemp("shared") / "out"
            done[args] = out, cli(*(a.replace("{out}", str(out)) for a in args), cwd=ROOT)
        return done[args]

    return run


def make_random_records(n: int, seed: int, max_obstacles: int = 8) -> list[dict]:
    """n random scenarios in a 10 x 10 arena, obstacles scattered between start and goal."""
    rng = np.random.default_rng(seed)
    records = []
    while len(records) < n:
        R = float(rng.uniform(0.1, 0.5))
        start = rng.uniform([0, 0], [3, 10])
        goal = rng.uniform([7, 0], [10, 10])
        obstacles = []
        for _ in range(int(rng.integers(0, max_obstacles + 1))):
            x, y = rng.uniform([2, 0], [8, 10])
            r = float(rng.uniform(0.2, 1.2))
            s = float(rng.choice([1.0, rng.uniform(0.7, 1.6)]))
            if min(math.hypot(x - p[0], y - p[1]) for p in (start, goal)) > r + R + 0.05:
                obstacles.append([float(x), float(y), r, s])
        records.append({"name": f"r{len(records)}", "start": start.tolist(), "goal": goal.tolist(), "robot_radius": R, "obstacles": obstacles})
    return records


@pytest.fixture(scope="session")
def random_scenarios() -> apfjax.Scenarios:
    return apfjax.Scenarios.from_records(make_random_records(120, seed=7), source="random")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """tests/helpers.SMALL run from the command line in 16-run chunks, no recording:
    (sweep file, output folder, the finished process)."""
    from tests.helpers import SMALL, cli

    folder = tmp_path_factory.mktemp("small")
    path = folder / "small.toml"
    path.write_text(SMALL)
    out = folder / "out"
    done = cli("sweep", str(path), "--out", str(out), "--trajectories", "none", "--chunk-size", "16")
    assert done.returncode == 0, done.stderr
    return path, out, done


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """tests/helpers.TINY, a finished 48-run sweep in 6 chunks of 8 (library call, this
    process): (sweep file, output folder, its results table)."""
    import pyarrow.parquet as pq

    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep
    from tests.helpers import TINY

    folder = tmp_path_factory.mktemp("tiny")
    path = folder / "tiny.toml"
    path.write_text(TINY)
    out = folder / "ref"
    run_sweep(load_sweep(path), out, chunk_runs=8, progress=False)
    return path, out, pq.read_table(out / "results.parquet")


@pytest.fixture(scope="module")
def design_run(tmp_path_factory):
    """tests/helpers.DESIGN as a Sobol' design of n = 4, a finished sweep in chunks of 24 runs
    (library call, this process): (sweep file, output folder)."""
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep
    from tests.helpers import DESIGN

    folder = tmp_path_factory.mktemp("design")
    path = folder / "sobol.toml"
    path.write_text(DESIGN.format(kind="sobol", n=4))
    out = folder / "out"
    run_sweep(load_sweep(path), out, chunk_runs=24, progress=False, report=False)
    return path, out


@pytest.fixture()
def small_sweep(tmp_path):
    """tests/helpers.SMALL written to a sweep file."""
    from tests.helpers import SMALL

    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    return path
