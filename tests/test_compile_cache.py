"""The persistent compile cache: a second process loads what the first compiled, the
switches that turn it off, a folder others may write to refused; and the command line's
help and input errors reached without importing JAX."""

import json
import os
import stat
import subprocess
import sys
import textwrap

import pyarrow.parquet as pq
import pytest

from tests.helpers import TINY, cli, tables_equal

pytestmark = pytest.mark.slow  # subprocesses: left out of the quick loop (-m "not slow")


def _sweep(tmp_path, out, cache, *extra, env=None):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    env = {**os.environ, "APFJAX_COMPILE_CACHE": str(cache), **(env or {})}
    done = subprocess.run([sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--quiet", "--chunk-size", "8",
                           *extra], capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr
    return json.loads((out / "manifest.json").read_text()), done


def test_a_second_process_compiles_nothing_new(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _sweep(tmp_path, tmp_path / "a", cache)
    folder = first["compile_cache"]["folder"]
    assert folder.startswith(str(cache) + "/jaxlib-")  # a subfolder per JAX version and processor
    assert first["compile_cache"]["programs_written"] >= 1 and first["compile_cache"]["programs_loaded"] == 0
    assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700
    second, _ = _sweep(tmp_path, tmp_path / "b", cache)
    assert second["compile_cache"]["programs_written"] == 0  # every program, the kernel's included, came from the cache
    assert second["compile_cache"]["programs_loaded"] == first["compile_cache"]["programs_written"]
    assert tables_equal(pq.read_table(tmp_path / "a" / "results.parquet"), pq.read_table(tmp_path / "b" / "results.parquet"))
    off, _ = _sweep(tmp_path, tmp_path / "c", cache, "--no-compile-cache")
    assert off["compile_cache"] == {"folder": None, "programs_loaded": 0, "programs_written": 0}
    assert tables_equal(pq.read_table(tmp_path / "a" / "results.parquet"), pq.read_table(tmp_path / "c" / "results.parquet"))


def test_kept_executables_gone_while_jaxs_entries_stay(tmp_path):
    """What an apfjax upgrade does (the kept executables' key names apfjax's sources; JAX's
    entries stay): the kernels come from JAX's cache, and are not kept from there (such an
    executable lost code when serialized, and every later sweep failed); every run works."""
    cache = tmp_path / "cache"
    first, _ = _sweep(tmp_path, tmp_path / "a", cache)
    folder = first["compile_cache"]["folder"]
    for p in os.listdir(folder):
        if p.startswith("apfjax-executable-"):
            os.unlink(os.path.join(folder, p))
    for name in ("b", "c", "d"):
        _sweep(tmp_path, tmp_path / name, cache)
        assert tables_equal(pq.read_table(tmp_path / "a" / "results.parquet"), pq.read_table(tmp_path / name / "results.parquet"))


def test_a_kept_executable_that_fails_to_run_is_compiled_again(tiny, monkeypatch):
    """A kept executable that loads but fails when run (JaxRuntimeError) is forgotten and
    its program compiled in this process; the chunk's results are the same."""
    import jax

    from apfjax import compile_cache
    from apfjax.sweep import chunks, kernel, load_sweep

    path, _, _ = tiny
    spec = load_sweep(path)
    scenarios = spec.load_scenarios()
    spec = spec.with_max_steps(scenarios)
    plan = chunks.plan_chunks(spec, len(scenarios), 8)
    inputs = chunks.chunk_inputs(spec, plan.chunks[0], scenarios)

    def broken(*_):
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_broadcast.2 not found (type id: 1)")

    forgotten = []
    monkeypatch.setattr(compile_cache, "load_executable", lambda key, args: broken)
    monkeypatch.setattr(compile_cache, "forget_executable", lambda key, args: forgotten.append(key))
    k = kernel.Kernel()
    out = k.run(inputs)
    assert len(forgotten) == 1 and len(out["status"]) == plan.chunks[0].runs
    monkeypatch.undo()
    again = kernel.Kernel().run(inputs)
    for name, values in out.items():
        assert (values == again[name]).all(), name


def test_the_environment_switches_it_off(tmp_path):
    manifest, _ = _sweep(tmp_path, tmp_path / "a", "off")
    assert manifest["compile_cache"]["folder"] is None


@pytest.mark.parametrize("setting", [{"APFJAX_COMPILE_CACHE_MB": "nan"}, {"APFJAX_COMPILE_CACHE_MB": "0"},
                                     {"APFJAX_COMPILE_CACHE": "~nosuchuser_apfjax/x"}, {"APFJAX_COMPILE_CACHE": "FILE"}])
def test_a_bad_setting_is_one_warning_and_the_sweep_runs(tmp_path, setting):
    (tmp_path / "FILE").write_text("not a folder")
    setting = {k: (str(tmp_path / "FILE") if v == "FILE" else v) for k, v in setting.items()}
    cache = setting.pop("APFJAX_COMPILE_CACHE", tmp_path / "cache")
    manifest, done = _sweep(tmp_path, tmp_path / "a", cache, env=setting)
    assert manifest["compile_cache"]["folder"] is None
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("apfjax: the compile cache is off:"), done.stderr


def test_a_folder_others_may_write_to_is_not_used(tmp_path):
    cache = tmp_path / "shared"
    cache.mkdir()
    cache.chmod(0o777)
    manifest, done = _sweep(tmp_path, tmp_path / "a", cache)
    assert manifest["compile_cache"]["folder"] is None
    assert "compile cache is off" in done.stderr and "others may write to it" in done.stderr
    assert not any(cache.iterdir())  # nothing made in it


def test_the_python_api_enables_it(tmp_path):
    script = textwrap.dedent(f"""
        import apfjax
        from apfjax import compile_cache
        folder = apfjax.enable_compilation_cache({str(tmp_path / 'c')!r})
        assert str(folder.parent) == {str(tmp_path / 'c')!r}
        compile_cache.listen()
        apfjax.rollout(apfjax.paper_cases(), apfjax.Params(), max_steps=50)
        print(compile_cache.counts()["hits"], compile_cache.counts()["writes"])
    """)
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr + runs[1].stderr
    (hits1, writes1), (hits2, writes2) = [map(int, r.stdout.split()) for r in runs]
    assert writes1 >= 1 and hits1 == 0 and writes2 == 0 and hits2 == writes1


def test_help_and_input_errors_import_no_jax(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[scenarios]]\ngenerator = "paper"\n[grid]\nw2 = [100, "a lot"]\n')
    script = textwrap.dedent(f"""
        import sys
        from apfjax.cli import main
        assert main(["sweep", {str(bad)!r}]) == 2
        assert main(["sweep", {str(tmp_path / 'missing.toml')!r}]) == 2
        assert main(["plan", "--paper", "--lam", "-1"]) == 2
        try:
            main(["--help"])
        except SystemExit:
            pass
        import apfjax
        assert apfjax.__version__ and apfjax.InputError
        print("jax" in sys.modules)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "False"
    assert "grid.w2" in done.stderr


def test_use_all_cores_before_jax_sets_the_environment():
    script = "import os, apfjax; apfjax.use_all_cores(); import jax; print(os.environ.get('JAX_NUM_CPU_DEVICES'), len(jax.devices()))"
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    cores = len(os.sched_getaffinity(0))
    assert done.stdout.split() == ([str(cores), str(cores)] if cores > 1 else ["None", "1"])


def test_dry_run_writes_nothing_and_says_what_it_would_run(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    env = {**os.environ, "APFJAX_COMPILE_CACHE": str(tmp_path / "cache")}
    done = cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--dry-run", env=env)
    assert done.returncode == 0, done.stderr
    text = done.stdout
    assert "48 runs = 6 grid points x 8 scenarios (paper: 3, random: 5)" in text
    assert "chunks: 6 of 1 x 8 runs; 6 to compute" in text
    assert "programs: 1, 0 of them already in the compile cache" in text and "estimated time: about" in text
    assert "nothing was written" in text and not out.exists()
    again = cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--dry-run", env=env)
    assert "programs: 1, 1 of them already in the compile cache" in again.stdout
    # a finished folder: the dry run refuses what the run would refuse, and changes nothing
    assert cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--quiet", env=env).returncode == 0
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    refused = cli("sweep", str(path), "--out", str(out), "--dry-run", env=env)
    assert refused.returncode == 2 and "holds a finished sweep" in refused.stderr
    forced = cli("sweep", str(path), "--out", str(out), "--dry-run", "--force", env=env)
    assert forced.returncode == 0 and "replaces the sweep there" in forced.stdout
    resumed = cli("sweep", str(path), "--out", str(out), "--dry-run", "--resume", env=env)
    assert resumed.returncode == 0 and "the run would do nothing" in resumed.stdout and "estimated" not in resumed.stdout
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    bad = cli("sweep", str(path), "--out", str(tmp_path / "x"), "--dry-run", "--chunk-size", "0")
    assert bad.returncode == 2 and not (tmp_path / "x").exists()


def test_dry_run_refuses_a_folder_another_process_holds(tmp_path):
    from apfjax.sweep.folder import FolderLock

    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    assert cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--quiet").returncode == 0
    lock = FolderLock(out)  # this process plays the other sweep
    try:
        held = cli("sweep", str(path), "--out", str(out), "--dry-run", "--resume")
    finally:
        lock.release()
    assert held.returncode == 2 and f"in use by another apfjax process (PID {os.getpid()})" in held.stderr
    assert cli("sweep", str(path), "--out", str(out), "--dry-run", "--resume").returncode == 0
