"""The persistent compile cache: a second process loads what the first compiled, the
switches that turn it off, a folder others may write to (or one the system cannot use)
refused, entries swapped or damaged compiled again and replaced once; and the command
line's help and input errors reached without importing JAX. The subprocess tests are
marked slow (left out of the quick loop, -m "not slow")."""

import json
import logging
import os
import stat
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from apfjax import compile_cache
from tests.helpers import TINY, cli, tables_equal

# Three kernel programs (one per heading count): three kept executables, and three JAX entries
# of kernels, to swap two and damage one of each.
THREE_KERNELS = """
name = "three"
max_steps = 60
[[scenarios]]
generator = "paper"
[grid]
K = [120, 90, 60]
lam = [0.2, 0.3]
"""


def _sweep(tmp_path, out, cache, *extra, env=None, sweep=TINY):
    path = tmp_path / "tiny.toml"
    path.write_text(sweep)
    env = {**os.environ, "APFJAX_COMPILE_CACHE": str(cache), **(env or {})}
    done = subprocess.run([sys.executable, "-m", "apfjax", "sweep", str(path), "--out", str(out), "--quiet", "--chunk-size", "8",
                           *extra], capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stderr
    return json.loads((out / "manifest.json").read_text()), done


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_kept_executable_that_fails_to_run_is_compiled_again(tiny, monkeypatch):
    """A kept executable that loads but fails when run (JaxRuntimeError) is forgotten and
    its program compiled in this process; the chunk's results are the same."""
    import jax

    from apfjax import compile_cache
    from apfjax.sweep import chunks, programs
    from apfjax.sweep.spec import load_sweep

    path, _, _ = tiny
    spec = load_sweep(path)
    scenarios = spec.load_scenarios()
    spec = spec.with_max_steps(scenarios)
    layout = chunks.layout_chunks(spec, len(scenarios), 8)
    inputs = chunks.chunk_inputs(spec, layout.chunks[0], scenarios)

    def broken(*_):
        raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_broadcast.2 not found (type id: 1)")

    forgotten = []
    monkeypatch.setattr(compile_cache, "load_executable", lambda key, args: broken)
    monkeypatch.setattr(compile_cache, "forget_executable", lambda key, args: forgotten.append(key))
    k = programs.Kernel()
    out = k.run(inputs)
    assert len(forgotten) == 1 and len(out["status"]) == layout.chunks[0].runs
    monkeypatch.undo()
    again = programs.Kernel().run(inputs)
    for name, values in out.items():
        assert (values == again[name]).all(), name


@pytest.mark.slow
def test_the_environment_switches_it_off(tmp_path):
    manifest, _ = _sweep(tmp_path, tmp_path / "a", "off")
    assert manifest["compile_cache"]["folder"] is None


@pytest.mark.slow
@pytest.mark.parametrize("setting", [{"APFJAX_COMPILE_CACHE_MB": "nan"}, {"APFJAX_COMPILE_CACHE_MB": "0"},
                                     {"APFJAX_COMPILE_CACHE": "~nosuchuser_apfjax/x"}, {"APFJAX_COMPILE_CACHE": "FILE"},
                                     {"APFJAX_COMPILE_CACHE": "LONG"}, {"APFJAX_COMPILE_CACHE": "LOOP"}])
def test_a_bad_setting_is_one_warning_and_the_sweep_runs(tmp_path, setting):
    (tmp_path / "FILE").write_text("not a folder")
    (tmp_path / "LOOP").symlink_to(tmp_path / "LOOP")
    named = {"FILE": str(tmp_path / "FILE"), "LOOP": str(tmp_path / "LOOP"), "LONG": str(tmp_path / ("x" * 5000))}
    setting = {k: named.get(v, v) for k, v in setting.items()}
    cache = setting.pop("APFJAX_COMPILE_CACHE", tmp_path / "cache")
    manifest, done = _sweep(tmp_path, tmp_path / "a", cache, env=setting)
    assert manifest["compile_cache"]["folder"] is None
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("apfjax: the compile cache is off:"), done.stderr
    assert len(lines[0]) < 400  # a 5,000-character path is shown cut


@pytest.mark.slow
def test_a_folder_others_may_write_to_is_not_used(tmp_path):
    cache = tmp_path / "shared"
    cache.mkdir()
    cache.chmod(0o777)
    manifest, done = _sweep(tmp_path, tmp_path / "a", cache)
    assert manifest["compile_cache"]["folder"] is None
    assert "compile cache is off" in done.stderr and "others may write to it" in done.stderr
    assert not any(cache.iterdir())  # nothing made in it


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_use_all_cores_before_jax_sets_the_environment():
    script = "import os, apfjax; apfjax.use_all_cores(); import jax; print(os.environ.get('JAX_NUM_CPU_DEVICES'), len(jax.devices()))"
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    cores = len(os.sched_getaffinity(0))
    assert done.stdout.split() == ([str(cores), str(cores)] if cores > 1 else ["None", "1"])


@pytest.mark.slow
def test_dry_run_writes_nothing_and_says_what_it_would_run(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    env = {**os.environ, "APFJAX_COMPILE_CACHE": str(tmp_path / "cache")}
    done = cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--dry-run", env=env)
    assert done.returncode == 0, done.stderr
    text = done.stdout
    assert "48 runs = 6 grid points x 8 scenarios (paper: 3, random: 5)" in text
    assert "6 chunks of 1 grid point x 8 scenarios; 6 to compute" in text
    assert "compiling 1 program to time it" in done.stderr  # it says why it takes a while, and how not to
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


@pytest.mark.slow
def test_dry_run_refuses_a_folder_another_process_holds(tmp_path):
    from apfjax.run_folder import RunFolder

    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "out"
    assert cli("sweep", str(path), "--out", str(out), "--chunk-size", "8", "--quiet").returncode == 0
    lock = RunFolder(out).lock()  # this process plays the other sweep
    try:
        held = cli("sweep", str(path), "--out", str(out), "--dry-run", "--resume")
    finally:
        lock.release()
    assert held.returncode == 2 and f"in use by another apfjax process (PID {os.getpid()})" in held.stderr
    assert cli("sweep", str(path), "--out", str(out), "--dry-run", "--resume").returncode == 0


def _swap(a: Path, b: Path) -> None:
    """Exchange two files' names (what a careless copy, a sync tool or an attack does)."""
    held = a.with_name(a.name + ".swapping")
    a.rename(held)
    b.rename(a)
    held.rename(b)


def _flip_a_byte(path: Path) -> None:
    """Damage a file in place, keeping its modification time (as a failing disk would)."""
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    before = path.stat()
    path.write_bytes(bytes(data))
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))


@pytest.fixture
def fresh_counts(monkeypatch):
    """This process's counts and its once-only warning, as a new process has them."""
    monkeypatch.setattr(compile_cache, "_counts", {"hits": 0, "writes": 0, "replaced": 0})
    monkeypatch.setattr(compile_cache, "_warned", threading.Event())


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "apfjax.compile_cache" and r.levelno >= logging.WARNING]


def test_a_jax_entry_read_by_a_name_not_its_own_is_replaced(tmp_path, caplog, fresh_counts):
    """The checked reader: entries swapped (the check moved with its entry or not) or
    damaged are misses, removed, with one warning in the process; written again, they
    are read back; one without a check (JAX's own reader wrote it) is replaced quietly."""
    from jax._src.lru_cache import LRUCache

    cache = compile_cache._CheckedCache(LRUCache(str(tmp_path), max_size=2**20), tmp_path)
    for key in "abcd":
        cache.put(key, f"program {key}".encode() * 100)
    assert cache.get("a") == b"program a" * 100
    _swap(tmp_path / "a-cache", tmp_path / "b-cache")
    _swap(tmp_path / "c-cache", tmp_path / "d-cache")
    _swap(tmp_path / "c-check", tmp_path / "d-check")  # the checks moved with them: keyed by the name, still refused
    caplog.set_level(logging.WARNING)
    assert [cache.get(k) for k in "abcd"] == [None] * 4
    assert len(_warnings(caplog)) == 1 and compile_cache.counts()["replaced"] == 4
    assert not any(tmp_path.glob("[abcd]-*"))  # the entry, its access time and its check
    cache.put("a", b"program a")
    assert cache.get("a") == b"program a"
    _flip_a_byte(tmp_path / "a-cache")
    assert cache.get("a") is None
    LRUCache(str(tmp_path), max_size=2**20).put("e", b"program e")  # unchecked
    assert cache.get("e") is None and len(_warnings(caplog)) == 1 and compile_cache.counts()["replaced"] == 5


def test_the_scan_removes_swapped_entries_for_jaxs_own_reader(tmp_path, caplog, fresh_counts):
    """What a process reading through JAX's own reader relies on: the scan when the cache
    is enabled removes the entries whose files changed and no longer match, keeps those
    that changed and still match (renewing their checks), and drops checks of evicted ones."""
    from jax._src.lru_cache import LRUCache

    cache = compile_cache._CheckedCache(LRUCache(str(tmp_path), max_size=2**20), tmp_path)
    for key in "abcde":
        cache.put(key, f"program {key}".encode())
    _swap(tmp_path / "a-cache", tmp_path / "b-cache")
    _flip_a_byte(tmp_path / "c-cache")
    (tmp_path / "d-cache").chmod(0o400)  # a new change time, the same bytes
    (tmp_path / "e-cache").unlink()  # as JAX evicts: its check stays behind
    caplog.set_level(logging.WARNING)
    compile_cache._scan(tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*-c*")) == ["d-cache", "d-check"]
    assert len(_warnings(caplog)) == 1 and compile_cache.counts()["replaced"] == 3
    assert cache.get("d") == b"program d"
    compile_cache._scan(tmp_path)
    assert len(_warnings(caplog)) == 1 and (tmp_path / "d-cache").exists()


def test_kept_executables_swapped_or_damaged_are_compiled_again(tmp_path, monkeypatch, caplog, fresh_counts):
    """A kept executable carries the digest of its name and bytes: one moved to another
    program's name, or damaged, is removed unread (never unpickled), with one warning."""
    import jax
    import jax.numpy as jnp

    monkeypatch.setattr(compile_cache, "_enabled_dir", tmp_path)
    x = jnp.arange(4.0)
    programs = {"add": jax.jit(lambda v: v + 1), "mul": jax.jit(lambda v: v * 3)}
    for key, f in programs.items():
        compile_cache.store_executable(key, (x,), f.lower(x).compile())
    assert [float(compile_cache.load_executable(key, (x,))(x)[1]) for key in programs] == [2.0, 3.0]
    add, mul = (compile_cache._executable_path((key, compile_cache._signature((x,)))) for key in programs)
    _swap(add, mul)
    caplog.set_level(logging.WARNING)
    assert compile_cache.load_executable("add", (x,)) is None and compile_cache.load_executable("mul", (x,)) is None
    assert not add.exists() and not mul.exists() and len(_warnings(caplog)) == 1
    compile_cache.store_executable("add", (x,), programs["add"].lower(x).compile())
    _flip_a_byte(add)
    assert compile_cache.load_executable("add", (x,)) is None and not add.exists() and len(_warnings(caplog)) == 1


def test_a_path_the_system_cannot_use_is_refused_not_raised(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    for root in (tmp_path / ("x" * 5000), tmp_path / "file" / "inside", tmp_path / "loop", tmp_path / ("y" * 300)):
        why = compile_cache.make_private_folder(root, root / "jaxlib-x")
        assert why and "\n" not in why and len(why) < 400, why


@pytest.mark.slow
def test_swapped_and_damaged_entries_are_replaced_once(tmp_path):
    """Two kept executables swapped and one damaged, and two JAX entries of kernels swapped
    (their checks too) and one damaged: the next sweep says so in one line, compiles those
    programs again and replaces them; the one after is silent and compiles nothing; every
    table is the table of a sweep without the cache."""
    cache = tmp_path / "cache"
    first, _ = _sweep(tmp_path, tmp_path / "a", cache, sweep=THREE_KERNELS)
    folder = Path(first["compile_cache"]["folder"])
    kept = sorted(folder.glob("apfjax-executable-*.bin"))
    kernels = sorted(folder.glob("jit_simulate_block_grid-*-cache"))
    others = [e for e in folder.glob("*-cache") if e not in kernels]  # JAX entries of small programs, if any
    assert len(kept) == 3 and len(kernels) == 3
    assert first["compile_cache"]["programs_written"] == len(kernels) + len(others)
    _swap(kept[0], kept[1])
    _swap(kernels[0], kernels[1])
    checks = [k.with_name(k.name.replace("-cache", "-check")) for k in kernels[:2]]
    if all(c.exists() for c in checks):
        _swap(*checks)  # a check moved with its entry does not vouch for it: it is keyed by the name
    _flip_a_byte(kept[2])
    _flip_a_byte(kernels[2])
    off, _ = _sweep(tmp_path, tmp_path / "off", cache, "--no-compile-cache", sweep=THREE_KERNELS)
    repaired, done = _sweep(tmp_path, tmp_path / "b", cache, sweep=THREE_KERNELS)
    lines = [ln for ln in done.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("apfjax: the compile cache in ") and "compiled again and replaced" in lines[0], done.stderr
    assert repaired["compile_cache"]["programs_written"] == 3  # the three kernels
    again, done = _sweep(tmp_path, tmp_path / "c", cache, sweep=THREE_KERNELS)
    assert done.stderr.strip() == ""
    assert again["compile_cache"]["programs_written"] == 0
    assert again["compile_cache"]["programs_loaded"] == len(kept) + len(others)  # the kernels as kept executables
    for name in ("a", "b", "c"):
        assert tables_equal(pq.read_table(tmp_path / "off" / "results.parquet"), pq.read_table(tmp_path / name / "results.parquet")), name


@pytest.mark.slow
def test_swapped_entries_are_replaced_once_for_jaxs_own_reader(tmp_path):
    """From Python without :func:`compile_cache.listen`, JAX reads its entries itself: the
    checks of those it wrote come at exit, and the scan when the cache is enabled removes
    the swapped ones; one line once, and the same numbers as without the cache."""
    script = textwrap.dedent(f"""
        import sys
        import apfjax
        if sys.argv[1] == "on":
            apfjax.enable_compilation_cache({str(tmp_path / 'c')!r})
        r = apfjax.rollout(apfjax.paper_cases(), apfjax.Params(), max_steps=50)
        import jax, numpy as np  # and two small programs of the user's own
        small = [jax.jit(f)(np.arange(3.0, dtype=np.float32)).tolist() for f in (lambda x: x * 3, lambda x: x - 1)]
        print(r.status.tolist(), r.path_length.tolist(), small)
    """)

    def run(setting):
        done = subprocess.run([sys.executable, "-c", script, setting], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return done

    off = run("off").stdout
    assert run("on").stdout == off
    entries = sorted((tmp_path / "c").glob("jaxlib-*/*-cache"), key=lambda p: p.stat().st_size)
    assert len(entries) >= 3
    _swap(entries[-1], entries[-2])  # the rollout's program and a small one
    _flip_a_byte(entries[0])
    repaired = run("on")
    lines = [ln for ln in repaired.stderr.splitlines() if ln.strip()]
    assert repaired.stdout == off and len(lines) == 1 and "compiled again and replaced" in lines[0], repaired.stderr
    again = run("on")
    assert again.stdout == off and again.stderr.strip() == ""


_ROLLOUT = textwrap.dedent("""
    import json, sys
    import jax
    if len(sys.argv) > 1:
        jax.config.update("jax_compilation_cache_dir", sys.argv[1])  # the user's own JAX cache
    import apfjax
    from apfjax import compile_cache
    sc = apfjax.paper_cases()
    r = apfjax.rollout(sc, apfjax.Params(lam=0.1), max_steps=50, trajectories=False)
    print(json.dumps({"counts": compile_cache.counts(), "dir": str(compile_cache.enabled_dir()),
                      "jax_dir": jax.config.jax_compilation_cache_dir, "status": r.status.tolist()}))
""")


@pytest.mark.slow  # three fresh interpreters
def test_rollout_loads_what_an_earlier_process_compiled(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "APFJAX_COMPILE_CACHE": str(cache)}

    def run(*args, env=env):
        done = subprocess.run([sys.executable, "-c", _ROLLOUT, *args], capture_output=True, text=True, env=env, timeout=600)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout.strip().splitlines()[-1])

    first, second = run(), run()
    assert first["dir"].startswith(str(cache)) and first["counts"]["writes"] >= 1
    assert second["counts"]["hits"] >= 1 and second["counts"]["writes"] == 0 and second["status"] == first["status"]
    off = run(env={**env, "APFJAX_COMPILE_CACHE": "off"})
    assert off["dir"] == "None" and off["counts"] == {"hits": 0, "writes": 0, "replaced": 0}
    own = tmp_path / "users-own-jax-cache"
    mine = run(str(own))  # a JAX cache the user set up: apfjax leaves it as it is
    assert mine["dir"] == "None" and mine["jax_dir"] == str(own)
