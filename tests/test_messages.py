"""Words while it works: every long phase of ``sweep``, ``plan`` and ``--dry-run`` says what
it does before it starts, on standard error, in order, and nothing under ``--quiet``."""

import pytest

from tests.helpers import TINY, cli

pytestmark = pytest.mark.slow  # subprocesses that compile


def _order(text: str, phrases: list[str]) -> list[int]:
    at = [text.find(p) for p in phrases]
    assert all(i >= 0 for i in at), (phrases, text)
    return at


def test_sweep_says_each_phase_in_order_and_nothing_when_quiet(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    env = {"APFJAX_COMPILE_CACHE": str(tmp_path / "cache")}
    done = cli("sweep", str(path), "--out", str(tmp_path / "a"), "--chunk-size", "8", env=env)
    assert done.returncode == 0, done.stderr
    at = _order(done.stderr, ["shortest paths for 8 scenes", "compiling 1 program, then 6 chunks of up to 8 runs",
                              "writing results.parquet and summary.csv (48 runs)", "writing 3 heatmaps and the recording",
                              "writing report.html"])
    assert at == sorted(at)
    # Another folder, the same program: now it is loaded, and the words say so.
    again = cli("sweep", str(path), "--out", str(tmp_path / "b"), "--chunk-size", "8", env=env)
    assert "loading 1 program from the compile cache, then 6 chunks" in again.stderr
    quiet = cli("sweep", str(path), "--out", str(tmp_path / "c"), "--chunk-size", "8", "--quiet", env=env)
    assert quiet.returncode == 0 and quiet.stderr == "", quiet.stderr


def test_plan_says_each_phase_and_nothing_when_quiet(tmp_path):
    done = cli("plan", "--paper", "--out", str(tmp_path / "p"))
    assert done.returncode == 0, done.stderr
    at = _order(done.stderr, ["compiling and stepping 3 scenarios", "shortest paths for 3 scenes", "writing the recording of 3 runs"])
    assert at == sorted(at)
    assert "3/3 reached" in done.stdout
    quiet = cli("plan", "--paper", "--trajectories", "none", "--quiet")
    assert quiet.returncode == 0 and quiet.stderr == "" and "3/3 reached" in quiet.stdout


def test_dry_run_estimates_without_compiling_on_request(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    env = {"APFJAX_COMPILE_CACHE": str(tmp_path / "cache")}
    dry = cli("sweep", str(path), "--out", str(out), "--chunk-size", "48", "--dry-run", "--no-calibrate", env=env)
    assert dry.returncode == 0, dry.stderr
    assert "compiling" not in dry.stderr
    assert not list((tmp_path / "cache").glob("apfjax-executable-*"))  # nothing compiled, so nothing kept
    assert "1 chunk of 6 grid points x 8 scenarios; 1 to compute" in dry.stdout
    assert "block adaptive K=120: 1 chunk, 48 runs; compiles in about" in dry.stdout
    assert "estimated time: at most about" in dry.stdout and "without compiling" in dry.stdout
    assert not out.exists()
    alone = cli("sweep", str(path), "--out", str(out), "--no-calibrate")
    assert alone.returncode == 2 and alone.stderr.count("\n") == 1 and "--no-calibrate" in alone.stderr and not out.exists()
