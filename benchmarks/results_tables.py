"""Markdown tables of the recorded benchmark results (``benchmarks/results/*.json``).

Pure formatting: this module imports neither JAX nor apfjax and sets nothing up, so the
documentation build (``docs/hooks.py``) and the benchmarks' ``--markdown`` options share
it. Each table is followed by a line naming the machine recorded with the result.

    TABLES[name](results_dir) -> markdown
"""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def load(name: str, results: Path = RESULTS) -> dict:
    return json.loads((Path(results) / f"{name}.json").read_text())


def grid(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def machine(result: dict) -> str:
    """The machine a result was recorded on, in one line (the JSON's ``machine`` field)."""
    m = result.get("machine", {})
    devices = m.get("devices", [])
    parts = [f"{m.get('cpu', 'unknown CPU')}, {m.get('cores', '?')} cores", f"{len(devices)} JAX device{'s' if len(devices) != 1 else ''}"]
    parts += [f"{label} {m[key]}" for key, label in (("python", "Python"), ("jax", "jax"), ("numpy", "NumPy")) if key in m]
    command = " ".join(["python", f"benchmarks/{result.get('benchmark', '?')}.py", *result.get("argv", [])])
    return f"*Recorded on: {', '.join(parts)}; `{command}`.*"


def _with_machine(table: str, result: dict) -> str:
    return f"{table}\n\n{machine(result)}"


def seconds(v: float) -> str:
    """3 significant digits, in s from 1 s up and in ms below."""
    return f"{v:.3g} s" if v >= 1 else f"{v * 1e3:.3g} ms"


def mega(v: float) -> str:
    return f"{v / 1e6:.2f}" if v >= 1e5 else f"{v / 1e6:.3f}"


# ------------------------------------------------------------------ benchmark 1: throughput


def throughput(results: Path = RESULTS) -> str:
    r = load("throughput", results)
    numba = lambda x: [f"{mega(x['numba_steps_per_s'])} M/s", f"{x['x_numba']:.2f}x"] if x.get("numba_steps_per_s") else ["-", "-"]  # noqa: E731
    rows = [[f"{x['obstacles']:,}", f"{mega(x['apfjax_steps_per_s'])} M/s", f"{x['numpy_loop_steps_per_s'] / 1e3:.1f} k/s",
             f"{x['numpy_batched_steps_per_s'] / 1e6:.3f} M/s", *numba(x), f"{x['x_loop']:.0f}x", f"{x['x_batched']:.0f}x",
             f"{x['compile_s']:.2f} s"]
            for x in r["rows"]]
    table = grid(["obstacles", "apfjax", "NumPy loop", "batched NumPy", "Numba", "vs Numba", "vs loop", "vs batched", "compile"], rows)
    return _with_machine(f"{r['scenarios']:,} scenarios x {r['steps']:,} steps, float32, scenario-steps per second.\n\n{table}", r)


# ------------------------------------------------------------------ benchmark 2: machine limit


def machine_limit(results: Path = RESULTS) -> str:
    r = load("machine_limit", results)
    rows = [[f"FMA, {k}", f"{v / 1e9:.1f} GFLOP/s"] for k, v in r["fma_flops_per_s"].items()]
    rows += [[f"exp, {k}", f"{v / 1e9:.2f} G exp/s"] for k, v in r["exp_per_s"].items()]
    rows += [["apfjax at 100 obstacles, every slot", f"{mega(r['apfjax_steps_per_s_100'])} M scenario-steps/s "
              f"({r['fma_flops_per_step']:,} FMA flops a step)"],
             ["apfjax's share of the FMA peak", f"{r['fraction_of_fma_peak']:.0%}"],
             ["apfjax's share of the 256-bit FMA peak", f"{r['fraction_of_default_width_peak']:.0%}"],
             ["compile at 100 obstacles, every slot", f"{r['compile_s_100']:.2f} s"]]
    return _with_machine(grid(["kernel", "rate"], rows), r)


# ------------------------------------------------------------------ benchmark 3: scaling


def _scaling(axis: str, label: str, results: Path, compile_row: bool = False) -> str:
    r = load("scaling", results)
    rows = r[axis]
    key = "grid_points" if axis == "grid" else axis
    body = [["M scenario-steps/s", *[f"{x['steps_per_s'] / 1e6:.3g}" for x in rows]],
            ["peak RSS", *[f"{x['peak_rss_mb']:.0f} MB" for x in rows]]]
    if compile_row:
        body.insert(1, ["compile", *[f"{x['compile_s']:.2f} s" for x in rows]])
    return _with_machine(grid([label, *[f"{x[key]:,}" for x in rows]], body), r)


def scaling_scenarios(results: Path = RESULTS) -> str:
    return _scaling("scenarios", "scenarios", results)


def scaling_obstacles(results: Path = RESULTS) -> str:
    return _scaling("obstacles", "obstacles (1,024 scenarios)", results, compile_row=True)


def scaling_steps(results: Path = RESULTS) -> str:
    return _scaling("steps", "steps (1,024 scenarios)", results)


def scaling_grid(results: Path = RESULTS) -> str:
    return _scaling("grid", "grid points (256 scenarios)", results)


# ------------------------------------------------------------------ benchmark 4: end to end


def end_to_end(results: Path = RESULTS) -> str:
    """The bundled sweeps phase by phase, cold and warm compile cache (the current
    version's runs only)."""
    r = load("end_to_end", results)
    rows = []
    for key, runs in r["results"].items():
        sweep, _, version = key.partition("|")
        if version != "this":
            continue
        for cache in ("cold", "warm"):
            run = runs[cache]
            p = run["phases"]
            rows.append([sweep if cache == "cold" else "", cache, f"{run['wall']:.2f}", f"{p['start-up']:.2f}", f"({p['reference']:.2f})",
                         f"{p['compile']:.2f}", f"{p['kernel']:.2f}", f"{p['outputs']:.2f}", f"{p['other']:.2f}",
                         f"{run['cache_mb']:.2f} MB"])
    table = grid(["sweep", "cache", "wall", "start-up", "reference", "compile", "kernel", "outputs", "other", "compile cache"], rows)
    return _with_machine(f"Seconds, fresh processes.\n\n{table}", r)


def end_to_end_startup(results: Path = RESULTS) -> str:
    r = load("end_to_end", results)
    start = r["startup"]["this"]
    rows = [[f"`apfjax {k}`" if k.startswith("-") else k, f"{v:.2f} s"] for k, v in start.items()]
    small = [[f"{x['runs']:,}", f"{x['max_steps']:,}", x["sweep kernel"], x["rollout"], x["rollout / kernel"], x["same steps"]]
             for x in r.get("small_sweep_vs_rollout", [])]
    text = grid(["command", "wall time"], rows)
    if small:
        text += "\n\nA one-point sweep's kernel against `apfjax.rollout` of the same runs (metrics only):\n\n"
        text += grid(["runs", "max_steps", "sweep kernel", "apfjax.rollout", "rollout / kernel", "same steps"], small)
    return _with_machine(text, r)


# ------------------------------------------------------------------ benchmark 5: report page


def report_page(results: Path = RESULTS) -> str:
    r = load("report_page", results)
    rows = [[x["sweep"], f"{x['runs']:,}", f"{x['MB']:.2f} MB", f"{x['write_s']:.2f} s", f"{x['load_median_s']:.2f} s",
             f"{x['load_max_s']:.2f} s"] for x in r["reports"]]
    text = grid(["bundled sweep", "runs", "report.html", "written in", "drawn in (median)", "drawn in (slowest)"], rows)
    if r.get("one_heatmap"):
        text += "\n\nOne heatmap of the paper sweep as a page of its own, each charting library inlined:\n\n"
        text += grid(["library", "page", "drawn in (median)", "drawn in (slowest)"],
                     [[x["library"], f"{x['MB']:.2f} MB", f"{x['load_median_s']:.2f} s", f"{x['load_max_s']:.2f} s"] for x in r["one_heatmap"]])
    return _with_machine(text, r)


# ------------------------------------------------------------------ benchmark 6: rollout devices


def rollout_devices(results: Path = RESULTS) -> str:
    r = load("rollout_devices", results)
    rows = [[x["devices"], f"{x['seconds']:.3f} s", f"{x['M_steps_per_s']:.2f}", f"{x['ratio']:.2f}x"] for x in r["rows"]]
    return _with_machine(f"`apfjax.rollout`, {r['scenarios']:,} ten-obstacle scenes x {r['steps']} steps, float32, metrics only.\n\n"
                         + grid(["JAX devices", "time", "M scenario-steps/s", "speed-up"], rows), r)


# ------------------------------------------------------------------ benchmark 7: work queue


def queue_rate(results: Path = RESULTS) -> str:
    r = load("queue_rate", results)
    rows = [[f"{x['obstacles']:,}", f"{x['arena']:g}", "yes" if x.get("culled") else "no", f"{x['runs']:,}", f"{x['mean_steps']:.1f}",
             f"{x['useful_M_s']:.2f}", f"{x['fixed_M_s']:.2f}", f"{x['useful_over_fixed']:.2f}", f"{x['tail_share']:.0%}",
             f"{x['idle_share']:.0%}", f"{x['lane_steps_over_fixed']:.2f}"] for x in r["rows"]]
    header = ["obstacles", "arena", "culled", "runs", "mean steps", "useful M/s (queue)", "M/s (fixed workload)", "queue / fixed",
              "lane steps in the tail", "lane steps idle", "lane-step rate / fixed"]
    return _with_machine(grid(header, rows), r)


# ------------------------------------------------------------------ benchmark 8: culling


def culling(results: Path = RESULTS) -> str:
    return _with_machine(culling_table(load("culling", results)), load("culling", results))


def culling_table(result: dict) -> str:
    """The cluttered-scenes table, from a result of ``benchmarks/culling.py``
    (``results/culling.json``); what ``culling.py --markdown`` prints."""
    at10 = next(r for r in result["rows"] if r["obstacles"] == 10)
    base = at10.get("adap_culled", at10["adap_all"])  # the default at 10 obstacles (its heading choice culled per step)
    lines = ["| obstacles | arena | adaptive, every slot | adaptive, culled | vs 10 obstacles | Numba (adaptive) | apfjax / Numba "
             "| traditional, every slot | traditional, culled | compile, every slot / culled |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        culled = "adap_culled" in r
        best = r.get("adap_culled", r["adap_all"])
        compile_s = f"{r['adap_all_compile_s']:.1f} / {r['adap_culled_compile_s']:.1f} s" if culled else f"{r['adap_all_compile_s']:.1f} s / -"
        cells = [f"{r['obstacles']:,}", f"{r['arena']:.0f}", mega(r["adap_all"]), mega(r["adap_culled"]) if culled else "-",
                 f"{best / base:.0%}", mega(r["numba"]) if "numba" in r else "-", f"{best / r['numba']:.2f}" if "numba" in r else "-",
                 mega(r["trad_all"]), mega(r["trad_culled"]) if "trad_culled" in r else "-", compile_s]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def culling_summary(results: Path = RESULTS) -> str:
    r = load("culling", results)
    return (f"Culled, 100 obstacles run at {r['ratio_100']:.0%} of the 10-obstacle rate and 1,000 obstacles at "
            f"{r['ratio_1000']:.0%}. At 10 obstacles apfjax ({r['apfjax_10_steps_per_s'] / 1e6:.2f} M scenario-steps/s in "
            f"the same run) is **{r['x_careful']:.1f}x** the best batched NumPy written for comparison "
            f"(`common.numpy_careful`, {r['numpy_careful_steps_per_s'] / 1e6:.3f} M/s on one core) and {r['x_simple']:.0f}x "
            f"the simpler batched NumPy of benchmark 1 ({r['numpy_simple_steps_per_s'] / 1e6:.3f} M/s); their outcomes "
            f"agreed on {r['numpy_agreement']:.0%} of the scenes checked. The machine's FMA peak in the same run was "
            f"{r['fma_peak'] / 1e9:.0f} GFLOP/s; apfjax at 10 obstacles did {r['fma_fraction_10']:.0%} of it"
            + (f", and ran at {r['floor_fraction_10']:.0%} of the step's cost floor ({r['step_floor_10'] / 1e6:.1f} M "
               "scenario-steps/s: two multiply-adds and a min per heading and obstacle and one exp per heading, at the "
               "measured peaks, everything else free)." if "step_floor_10" in r else ".")
            + numba_ratios(r))


def numba_ratios(r: dict) -> str:
    """`` Against the Numba baseline ...``: apfjax's rate over the strongest Numba
    baseline's at 10, 100 and 1,000 obstacles, where the result has it (else empty)."""
    cells = []
    for row in r["rows"]:
        if "numba" in row and row["obstacles"] in (10, 100, 1000):
            cells.append(f"{row.get('adap_culled', row['adap_all']) / row['numba']:.2f}x at {row['obstacles']:,} obstacles")
    return (" Against the strongest Numba baseline (a thread per scenario, an exact per-step cull, a fast float32 exp) "
            f"apfjax ran {', '.join(cells)}.") if cells else ""


# ------------------------------------------------------------------ benchmark 9: the Numba baseline


def numba_baseline(results: Path = RESULTS) -> str:
    """``numba_baseline.py --time``: apfjax and the Numba variants in one process (its rows
    are already formatted)."""
    r = load("numba_baseline", results)
    columns = ["obstacles", "implementation", "M scenario-steps/s", "x apfjax", "M per CPU-s", "x apfjax (CPU)", "compile s"]
    rows = [[str(x.get(c, "")) for c in columns] for x in r["rows"]]
    return _with_machine(f"{r['scenarios']:,} scenarios x {r['steps']} steps, float32, best of several repeats.\n\n"
                         + grid(columns, rows), r)


# ------------------------------------------------------------------ benchmark 10: every contender


def contenders_table(result: dict) -> str:
    """Every implementation's rate at each scene setting, from a result of
    ``benchmarks/contenders.py`` (``results/contenders.json``); what ``--markdown`` prints."""
    labels = list(dict.fromkeys(r["scenes"] for r in result["rows"]))
    names = list(dict.fromkeys(r["implementation"] for r in result["rows"]))
    at = {(r["implementation"], r["scenes"]): r for r in result["rows"]}
    rows = []
    for name in names:
        cells = [f"{_rate(at[name, s]['steps_per_s'])} ({_times(at[name, s]['x_rollout'])})" if (name, s) in at else "-" for s in labels]
        agree = [at[name, s]["outcomes_equal"] for s in labels if (name, s) in at and at[name, s]["outcomes_equal"] is not None]
        lo, hi = (f"{min(agree):.0%}", f"{max(agree):.0%}") if agree else ("-", "-")
        rows.append([name, *cells, lo if lo == hi else f"{lo} to {hi}"])
    return grid(["implementation", *labels, "outcomes = apfjax.rollout's"], rows)


def contenders_budgets(results: Path = RESULTS) -> str:
    """apfjax's every-lane program against its work queue by step budget
    (``results/contenders.json``'s ``budgets``)."""
    r = load("contenders", results)
    labels = list(dict.fromkeys(x["scenes"] for x in r["budgets"]))
    budgets = sorted({x["steps"] for x in r["budgets"]})
    at = {(x["scenes"], x["steps"]): x for x in r["budgets"]}
    rows = [[label, *(f"{at[label, k]['every_lane_x_queue']:.2f} ({at[label, k]['unreachable_share']:.0%})" if (label, k) in at
                      else "-" for k in budgets)] for label in labels]
    return _with_machine(grid(["scenes", *(f"{k} steps" for k in budgets)], rows), r)


def _rate(v: float) -> str:
    """M/s to 3 significant digits (the NumPy loop runs at thousandths of apfjax's rate)."""
    return f"{v / 1e6:.2f}" if v >= 1e6 else f"{v / 1e6:.3g}"


def _times(x: float) -> str:
    return f"{x:.2f}x" if x >= 0.1 else f"{x:.2g}x"


def contenders(results: Path = RESULTS) -> str:
    r = load("contenders", results)
    return _with_machine(f"M scenario-steps/s (and times `apfjax.rollout`), {r['scenarios']:,} scenes, at most {r['steps']} steps "
                         f"a run, best of {r['repeats']}; outcomes (status and steps) compared on the first {r['check_scenarios']} "
                         "scenes of each setting.\n\n" + contenders_table(r), r)


# ------------------------------------------------------------------ the shortest-path reference


def shortest_paths(results: Path = RESULTS) -> str:
    r = load("shortest_paths", results)
    rows = [[f"{x['obstacles']:,}", x["arena"], seconds(x["batched_ms"] / 1e3), seconds(x["alone_ms"] / 1e3), f"{x['feasible']:.0%}"]
            for x in r["rows"]]
    sweeps = [[x["sweep"], f"{x['scenarios']:,}", x["obstacles"], seconds(x["reference_s"]), seconds(x["ms_per_scenario"] / 1e3)]
              for x in r.get("sweeps", [])]
    text = "Per scenario, random clutter at the bundled random sweep's density:\n\n"
    text += grid(["obstacles", "arena", "batched", "alone", "feasible"], rows)
    if sweeps:
        text += "\n\nThe bundled sweeps' scenarios (computed once a scenario, not once a run):\n\n"
        text += grid(["sweep", "scenarios", "obstacles", "reference", "per scenario"], sweeps)
    return _with_machine(text, r)


TABLES = {
    "throughput": throughput, "machine_limit": machine_limit, "scaling_scenarios": scaling_scenarios,
    "scaling_obstacles": scaling_obstacles, "scaling_steps": scaling_steps, "scaling_grid": scaling_grid,
    "end_to_end": end_to_end, "end_to_end_startup": end_to_end_startup, "report_page": report_page,
    "rollout_devices": rollout_devices, "queue_rate": queue_rate, "culling": culling, "culling_summary": culling_summary,
    "numba_baseline": numba_baseline, "shortest_paths": shortest_paths, "contenders": contenders,
    "contenders_budgets": contenders_budgets,
}
