"""Benchmark 4: the main job end to end, phase by phase, against a baseline revision.

`apfjax sweep` on the bundled sweeps in fresh processes, as a user runs it, with an empty
compile cache (cold) and again with the cache it left (warm), side by side with a
baseline version of apfjax (a git revision, run from a temporary worktree by the same
Python) in the same run; a one-point sweep's kernel against `apfjax.rollout`; and the
start-up of `apfjax --help` and of a bad-input error.

    python benchmarks/end_to_end.py [--sweeps paper,random,traps] [--baseline REV] [--repeats N]

Each figure is the best of ``--repeats`` runs (default 1). Phases come from each run's
manifest; "start-up" is the process's wall time before the sweep began (Python, imports,
JAX), "other" what the manifest's phases leave out (folder, manifest, sessions).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_BASELINE = "1853cbc"  # main before the work on the speed of the main job (issue 14)
PHASES = ("start-up", "scenarios", "reference", "compile", "kernel", "outputs", "other")


def phases(wall: float, t: dict) -> dict:
    """The phases of one run from its manifest's timings (either version's names). This
    version computes the reference in a thread while the first chunk compiles: its time
    is shown but not taken out of "other" (which holds the JAX import, folder and
    manifest work)."""
    outputs = sum(t.get(k, 0.0) for k in ("tables_s", "heatmaps_and_recording_s", "tables_and_heatmaps_s", "recording_s"))
    concurrent = "heatmaps_and_recording_s" in t
    known = {"start-up": wall - t["total_s"], "scenarios": t.get("scenarios_s", 0.0), "reference": t.get("reference_s", 0.0),
             "compile": t["compile_s"], "kernel": t["kernel_s"], "outputs": outputs}
    known["other"] = wall - sum(v for k, v in known.items() if not (concurrent and k == "reference"))
    return known


def run_sweep(python_path: Path, sweep: Path, out: Path, cache: Path | None, force: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": str(python_path)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["APFJAX_COMPILE_CACHE"] = str(cache) if cache else "off"
    cmd = [sys.executable, "-m", "apfjax", "sweep", str(sweep), "--out", str(out), "--quiet"] + (["--force"] if force else [])
    t = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=python_path)
    wall = time.perf_counter() - t
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr}")
    manifest = json.loads((out / "manifest.json").read_text())
    size = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file()) if cache and cache.exists() else 0
    cache_counts = manifest.get("compile_cache")
    if cache_counts:  # the counts, not the temporary folder's path
        cache_counts = {k: v for k, v in cache_counts.items() if k != "folder"}
    return {"wall": wall, "phases": phases(wall, manifest["timings"]), "compile_cache": cache_counts, "cache_mb": size / 2**20}


def best(runs: list[dict]) -> dict:
    return min(runs, key=lambda r: r["wall"])


def startup(python_path: Path, bad: Path, repeats: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(python_path)}
    out = {}
    for label, args in (("--help", ["--help"]), ("bad input", ["sweep", str(bad)])):
        times = []
        for _ in range(max(3, repeats)):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "apfjax", *args], env=env, capture_output=True, cwd=python_path)
            times.append(time.perf_counter() - t)
        out[label] = min(times)
    return out


SMALL_SWEEP = """
name = "single"
[[scenarios]]
generator = "random"
count = {count}
seed = 5
obstacles = 10
[params]
sigma = 0.75
"""


def small_sweep_vs_rollout(counts=(1000, 4096), repeats: int = 3) -> list[dict]:
    """A one-point sweep of ``count`` runs (at most the kernel's 4,096 lanes): the sweep's
    kernel (every run in a lane of its own, trajectories kept, split over the devices)
    against ``apfjax.rollout`` of the same runs (one device, metrics only: its fastest form),
    best of ``repeats`` after compiling, in this process."""
    from apfjax.cli import use_all_cores

    use_all_cores()
    import apfjax
    from apfjax.sweep import chunks as chunking
    from apfjax.sweep.programs import Kernel
    from apfjax.sweep.spec import load_sweep

    rows = []
    for count in counts:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "single.toml"
            path.write_text(SMALL_SWEEP.format(count=count))
            spec = load_sweep(path)
            scenarios, _ = spec.load_sources()
            spec = spec.with_max_steps(scenarios)
        layout = chunking.layout_chunks(spec, len(scenarios), chunking.default_chunk_runs(120, scenarios.capacity))
        assert len(layout) == 1
        inputs = chunking.chunk_inputs(spec, layout.chunks[0], scenarios)
        kernel = Kernel()
        kernel.run(inputs)  # compiles
        sweep_s = common.best_time(lambda: kernel.run(inputs), repeats)
        params = apfjax.Params(**{k: v for k, v in spec.grid_point(0).items()})
        apfjax.rollout(scenarios, params, max_steps=spec.max_steps, trajectories=False)  # compiles
        rollout_s = common.best_time(lambda: apfjax.rollout(scenarios, params, max_steps=spec.max_steps, trajectories=False),
                                     repeats)
        a = kernel.run(inputs)
        b = apfjax.rollout(scenarios, params, max_steps=spec.max_steps, trajectories=False)
        agree = float((a["steps"] == b.steps.reshape(-1)).mean())
        rows.append({"runs": count, "max_steps": spec.max_steps, "program": kernel.program_key(inputs)[-2],
                     "sweep kernel": f"{sweep_s:.3f} s", "rollout": f"{rollout_s:.3f} s", "rollout / kernel": f"{rollout_s / sweep_s:.2f}x",
                     "same steps": f"{agree:.1%}"})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", default="paper,random,traps", help="bundled sweeps to run, comma-separated [paper,random,traps]")
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help=f"git revision to compare with ('none': skip) [{DEFAULT_BASELINE}]")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each, the best kept [1]")
    ap.add_argument("--small-only", action="store_true", help="only the small sweeps against rollout")
    args = ap.parse_args()
    if args.small_only:
        print(common.table(small_sweep_vs_rollout(), ["runs", "max_steps", "program", "sweep kernel", "rollout", "rollout / kernel",
                                                      "same steps"]))
        return
    sweeps = [s.strip() for s in args.sweeps.split(",") if s.strip()]
    tmp = Path(tempfile.mkdtemp(prefix="apfjax-e2e-"))
    versions = {"this": ROOT}
    try:
        if args.baseline != "none":
            worktree = tmp / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(worktree), args.baseline],
                           check=True, capture_output=True)
            versions = {f"baseline {args.baseline}": worktree, "this": ROOT}
        bad = tmp / "bad.toml"
        bad.write_text('name = "bad"\n[[scenarios]]\ngenerator = "paper"\n[grid]\nw2 = [100, "a lot"]\n')
        results = {}
        for sweep in sweeps:
            path = ROOT / "sweeps" / f"{sweep}.toml"
            for label, where in versions.items():
                cold, warm = [], []
                for r in range(args.repeats):
                    cache = tmp / f"cache-{label.replace(' ', '_')}-{sweep}-{r}"
                    out = tmp / f"out-{label.replace(' ', '_')}-{sweep}"
                    cold.append(run_sweep(where, path, out, cache, force=out.exists()))
                    warm.append(run_sweep(where, path, out, cache, force=True))
                    shutil.rmtree(cache, ignore_errors=True)
                results[(sweep, label)] = {"cold": best(cold), "warm": best(warm)}
                print(f"{sweep} {label}: cold {best(cold)['wall']:.2f} s, warm {best(warm)['wall']:.2f} s", file=sys.stderr)
        starts = {label: startup(where, bad, args.repeats) for label, where in versions.items()}
    finally:
        if args.baseline != "none" and (tmp / "baseline").exists():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "baseline")], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)

    rows = []
    for (sweep, label), r in results.items():
        for cache in ("cold", "warm"):
            run = r[cache]
            rows.append({"sweep": sweep, "version": label, "cache": cache, "wall": f"{run['wall']:.2f}",
                         **{p: f"{run['phases'][p]:.2f}" for p in PHASES},
                         "programs loaded": (run["compile_cache"] or {}).get("programs_loaded", "-") if run["compile_cache"] else "-",
                         "cache MB": f"{run['cache_mb']:.2f}" if run["compile_cache"] else "-"})
    print(common.table(rows, ["sweep", "version", "cache", "wall", *PHASES, "programs loaded", "cache MB"]))
    if len(versions) == 2:
        base, this = list(versions)
        print("\nend to end, baseline / this (higher is faster):")
        ratio_rows = []
        for sweep in sweeps:
            b, t = results[(sweep, base)], results[(sweep, this)]
            ratio_rows.append({"sweep": sweep, "cold": f"{b['cold']['wall'] / t['cold']['wall']:.2f}x",
                               "warm": f"{b['warm']['wall'] / t['warm']['wall']:.2f}x",
                               "this cold": f"{t['cold']['wall']:.2f} s", "this warm": f"{t['warm']['wall']:.2f} s"})
        print(common.table(ratio_rows, ["sweep", "cold", "warm", "this cold", "this warm"]))
    small = small_sweep_vs_rollout()
    print("\na one-point sweep's kernel against apfjax.rollout of the same runs (best of 3, after compiling):")
    print(common.table(small, ["runs", "max_steps", "program", "sweep kernel", "rollout", "rollout / kernel", "same steps"]))
    print("\nstart-up (best of 3):")
    print(common.table([{"version": v, **{k: f"{s:.2f} s" for k, s in d.items()}} for v, d in starts.items()],
                       ["version", "--help", "bad input"]))
    path = common.write("end_to_end", {
        "results": {f"{s}|{v}": r for (s, v), r in results.items()}, "startup": starts, "baseline": args.baseline,
        "small_sweep_vs_rollout": small,
    })
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
