"""Regenerate the measured parts of docs/barn.md and its picture, docs/barn_worlds.png.

Runs the bundled BARN sweep as a user does (``apfjax sweep sweeps/barn.toml``, a new
folder, a compile cache of its own so that the wall time is a first run's), then the
comparisons the page quotes, as printed by the command line, and writes each into the
fenced block that follows its marker line ``<!-- barn:NAME -->`` in docs/barn.md:

* ``wall``: the sweep's wall time, the machine, and the sweep's own timing line;
* ``best``: ``apfjax compare DIR --axis variant --best barn_score``;
* ``score``: the same with ``--metric barn_score``;
* ``restore``: the pooled lines of ``apfjax compare DIR --axis restore``;
* ``settings``: the best grid points of each field by mean BARN score (summary.csv);
* ``paths``: the exact shortest path against BARN's reference path over the 300 worlds;
* ``reached``: the score and the time of the runs that reached the goal.

The picture: three of the worlds the two chosen settings were compared on (where the
adaptive setting reached the goal and the traditional one did not, where the adaptive one
collided, and where both reached it), each with its cylinders, the exact shortest path,
BARN's reference path and the two settings' runs, replayed with :func:`apfjax.rollout`
(their outcomes checked against results.parquet).

    python docs/make_barn.py
"""

from __future__ import annotations

import csv
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "barn.md"
PICTURE = ROOT / "docs" / "barn_worlds.png"
MARKER = "<!-- barn:{} -->"
FENCE = re.compile(r"(<!-- barn:(\w+) -->\n```[a-z]*\n)((?:(?!```).)*)(```)", re.DOTALL)  # a block holds no fence


def cpu() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def apfjax(*args: str, env: dict | None = None) -> str:
    done = subprocess.run([sys.executable, "-m", "apfjax", *args], capture_output=True, text=True, env=env, cwd=ROOT)
    if done.returncode != 0:
        raise SystemExit(f"apfjax {' '.join(args)} failed:\n{done.stderr}")
    return done.stdout


def report_lines(text: str) -> str:
    """The comparison as printed, without the lines naming the files it wrote."""
    return "\n".join(line for line in text.splitlines() if not line.startswith(("wrote ", "apfjax report "))).rstrip()


def pooled(text: str) -> str:
    lines = report_lines(text).splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith("measure "))
    return "\n".join([lines[0]] + lines[start:])


def best_settings(summary: Path, per_variant: dict) -> str:
    from apfjax.tables import format_table

    rows = list(csv.DictReader(summary.open()))
    out = []
    for variant, n in per_variant.items():
        mine = sorted((r for r in rows if r["variant"] == variant), key=lambda r: -float(r["mean_barn_score"]))[:n]
        for r in mine:
            setting = (f"restore={r['restore']} sigma={float(r['sigma']):g} w2={float(r['w2']):g}" if variant == "adaptive"
                       else f"eta={float(r['eta']):g} rho0={float(r['rho0']):g}")
            out.append({"variant": variant, "setting": setting, "reached": f"{float(r['success_rate']):.3f}",
                        "collided": f"{float(r['collision_rate']):.3f}", "timeout": f"{float(r['timeout_rate']):.3f}",
                        "mean_barn_score [95% CI]": f"{float(r['mean_barn_score']):.4f} [{float(r['barn_score_ci_low']):.4f}, "
                                                    f"{float(r['barn_score_ci_high']):.4f}]"})
    return format_table(out, list(out[0]))


def path_ratios(results: Path) -> tuple[str, np.ndarray]:
    t = pq.read_table(results, columns=["scenario_index", "shortest_length", "reference_path_length"]).to_pandas()
    per = t.groupby("scenario_index").first()
    ratio = (per["shortest_length"] / per["reference_path_length"]).to_numpy()
    q = np.quantile(ratio, [0.0, 0.25, 0.5, 0.75, 1.0])
    text = (f"exact shortest path / BARN reference path over {len(ratio)} worlds: min {q[0]:.3f}, quartiles {q[1]:.3f} "
            f"{q[2]:.3f} {q[3]:.3f}, max {q[4]:.3f}\nexact shortest path: {per['shortest_length'].min():.2f} to "
            f"{per['shortest_length'].max():.2f} m; BARN reference path: {per['reference_path_length'].min():.2f} to "
            f"{per['reference_path_length'].max():.2f} m")
    return text, ratio


def reached_runs(results: Path) -> str:
    t = pq.read_table(results, columns=["status", "barn_score", "time", "reference_path_length"]).to_pandas()
    r = t[t["status"] == "reached"]
    score = np.quantile(r["barn_score"], [0.0, 0.5, 1.0])
    ratio = np.quantile(r["time"] / (r["reference_path_length"] / 2), [0.0, 0.5, 1.0])
    return (f"{len(r):,} reached runs of {len(t):,}: barn_score min {score[0]:.3f}, median {score[1]:.3f}, max {score[2]:.3f}; "
            f"time / T_opt min {ratio[0]:.2f}, median {ratio[1]:.2f}, max {ratio[2]:.2f}")


def chosen_worlds(results: Path, a: dict, b: dict, compared: set) -> list[tuple[int, str]]:
    """(world index, why, status of a, status of b) for the picture: the first compared-on
    world of each kind."""
    t = pq.read_table(results).to_pandas()

    def statuses(setting):
        rows = t
        for k, v in setting.items():
            rows = rows[rows[k] == v]
        return dict(zip(rows["scenario_index"], zip(rows["scenario"], rows["status"])))

    sa, sb = statuses(a), statuses(b)
    kinds = [("adaptive reached, traditional did not", lambda x, y: x == "reached" and y != "reached"),
             ("adaptive collided", lambda x, y: x == "collided"),
             ("both reached", lambda x, y: x == "reached" and y == "reached")]
    out = []
    for why, test in kinds:
        pick = next((s for s in sorted(compared) if test(sa[s][1], sb[s][1])), None)
        if pick is not None:
            out.append((int(sa[pick][0].removeprefix("barn-")), why, sa[pick][1], sb[pick][1]))
    return out


def draw(worlds, a: dict, b: dict, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    import apfjax
    from apfjax.worlds import barn

    recs = barn.records([w for w, *_ in worlds])
    scenarios = apfjax.Scenarios.from_records(recs, source="barn")
    exact = apfjax.shortest_paths(scenarios)
    runs = {label: apfjax.rollout(scenarios, apfjax.Params(**setting), trajectories=True)
            for label, setting in (("adaptive", a), ("traditional", b))}
    fig, axes = plt.subplots(1, len(worlds), figsize=(3.3 * len(worlds), 7.4), constrained_layout=True)
    axes = np.atleast_1d(axes)
    colours = {"adaptive": "#1f77b4", "traditional": "#d62728"}
    for k, (ax, (w, why, status_a, status_b)) in enumerate(zip(axes, worlds)):
        world = barn.world(w)
        ob = world["obstacles"]
        ax.add_collection(PatchCollection([Circle((x, y), r) for x, y, r in ob], facecolor="#555555", edgecolor="none"))
        ax.plot(*world["path"].T, color="#2ca02c", lw=1.6, ls="--", label=f"BARN reference path ({world['path_length']:.2f} m)")
        ax.plot(*exact.paths[k].T, color="black", lw=1.2, label=f"exact shortest path ({exact.length[k]:.2f} m)")
        for label, status in (("adaptive", status_a), ("traditional", status_b)):
            result = runs[label]
            got, steps, pos = str(result.status_names[k]), int(result.steps[k]), result.positions[k]
            if got != status:
                raise SystemExit(f"barn-{w}, {label}: the replay gives {got}, results.parquet {status}")
            ax.plot(*pos[: steps + 1].T, color=colours[label], lw=1.4, label=f"{label}: {status}")
            ax.add_patch(Circle(pos[steps], barn.ROBOT_RADIUS, facecolor="none", edgecolor=colours[label], lw=1.0))
        ax.plot(*barn.START, "o", color="black", ms=6)
        ax.plot(*barn.GOAL, "*", color="black", ms=11)
        ax.set_aspect("equal")
        ax.set_xlim(-5.2, 0.7)
        ax.set_ylim(-0.3, 13.6)
        ax.set_title(f"barn-{w}: {why}", fontsize=10)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.04), fontsize=8, frameon=False)
        ax.tick_params(labelsize=8)
    setting_a = ", ".join(f"{k}={a[k]:g}" if not isinstance(a[k], str) else f"{k}={a[k]}" for k in ("restore", "sigma", "w2"))
    setting_b = ", ".join(f"{k}={b[k]:g}" for k in ("eta", "rho0"))
    fig.suptitle(f"adaptive ({setting_a}) and traditional ({setting_b})\non held-out BARN worlds; circles: the robot where it stopped",
                 fontsize=10)
    fig.savefig(target, dpi=110)
    plt.close(fig)


def main() -> None:
    from apfjax.compare.statistics import compare

    blocks = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "barn"
        env = {**os.environ, "APFJAX_COMPILE_CACHE": str(Path(tmp) / "compile-cache")}
        t = time.perf_counter()
        printed = apfjax("sweep", "sweeps/barn.toml", "--out", str(out), env=env)
        wall = time.perf_counter() - t
        timing = next(line for line in printed.splitlines() if line.startswith("barn: ") and " runs " in line)
        blocks["wall"] = (f"apfjax sweep sweeps/barn.toml: {wall:.1f} s wall, a first run (nothing in the compile cache), "
                          f"on {os.cpu_count()} cores of an {cpu()}\n{timing}")
        blocks["best"] = report_lines(apfjax("compare", str(out), "--axis", "variant", "--best", "barn_score"))
        blocks["score"] = report_lines(apfjax("compare", str(out), "--axis", "variant", "--best", "barn_score",
                                              "--metric", "barn_score"))
        blocks["restore"] = pooled(apfjax("compare", str(out), "--axis", "restore"))
        blocks["settings"] = best_settings(out / "summary.csv", {"adaptive": 5, "traditional": 3})
        blocks["paths"], _ = path_ratios(out / "results.parquet")
        blocks["reached"] = reached_runs(out / "results.parquet")
        comparison = compare([out], axis="variant", best="barn_score")
        a = {**comparison.best["a"], "variant": "adaptive"}
        b = {**comparison.best["b"], "variant": "traditional"}
        compared = set(np.nonzero(comparison.settings[0]["_rows_a"] >= 0)[0].tolist())  # by scenario index
        worlds = chosen_worlds(out / "results.parquet", a, b, compared)
        draw(worlds, a, b, PICTURE)
        print(f"docs/{PICTURE.name}: worlds {', '.join(f'barn-{w} ({why})' for w, why, *_ in worlds)}")
    text = PAGE.read_text()
    found = {m.group(2) for m in FENCE.finditer(text)}
    missing = set(blocks) - found
    if missing:
        raise SystemExit(f"docs/barn.md has no marker for {', '.join(sorted(missing))}")
    text = FENCE.sub(lambda m: m.group(1) + (blocks[m.group(2)] + "\n" if m.group(2) in blocks else m.group(3)) + m.group(4), text)
    PAGE.write_text(text)
    for name, body in blocks.items():
        print(f"--- {name}\n{body}")


if __name__ == "__main__":
    main()
