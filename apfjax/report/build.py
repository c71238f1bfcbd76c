"""Gather a finished run folder into a report and write ``report.html``.

:func:`write_report` is what ``apfjax sweep`` (at its end) and ``apfjax report DIR``
call: under the folder's lock, ``report.html`` is listed in the manifest before it is
written (so ``apfjax sweep --force`` removes it), written to a temporary name and
renamed, and its SHA-256 recorded in the manifest (``report``). Every file it reads is
verified first against the checksum the manifest holds for it.
"""

from __future__ import annotations

import dataclasses
import datetime
import html
import time
from pathlib import Path

from apfjax.compare.writing import REPORTED_CSV
from apfjax.errors import InputError
from apfjax.files import arrow_source
from apfjax.manifest import Manifest
from apfjax.results_check import check_results
from apfjax.run_folder import LOCK, RunFolder

REPORT = "report.html"
REPORT_ADVICE = "move it away, or run without a report (report=False)"  # for a report.html apfjax did not write
COMPARE_CSV = REPORTED_CSV  # the comparisons a report shows
FILE_NOTES = {
    "results.parquet": "one row per run: parameters, outcome and metrics, the shortest-path reference",
    "summary.csv": "one row per grid point (and scenario source): rates, Wilson intervals, medians",
    "reference.parquet": "each scenario's shortest free path: feasible, length and its pieces",
    "trajectories.rrd": "the logged runs, scenes and heatmaps for the Rerun viewer",
    "sweep.toml": "the resolved sweep: reruns as it is",
    "manifest.json": "what apfjax wrote here, with checksums, timings, versions and devices",
    REPORT: "the page you are reading (apfjax report DIR writes it again)",
}


def _name(folder: Path) -> str:
    """The folder's own name, as the page calls it (the path, for the root)."""
    resolved = folder.resolve()
    return resolved.name or str(resolved)


def _size(path: Path) -> str:
    try:
        n = path.stat().st_size
    except OSError:
        return "-"
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return "-"


def _first_names(path: Path, S: int) -> list:
    """(S,) scenario names by index: the first grid point's rows of results.parquet."""
    import pyarrow.parquet as pq

    names: list = []
    for batch in pq.ParquetFile(arrow_source(path)).iter_batches(columns=["scenario"], batch_size=max(1, min(S, 65536))):
        names += batch.column("scenario").to_pylist()
        if len(names) >= S:
            break
    return names[:S]


def _gallery(folder: Path, manifest: Manifest, spec, rows: list, names: list, S: int) -> tuple:
    """(gallery for the page, the runs to look up in results.parquet, a check to run with
    what the lookup found)."""
    from apfjax.report import gallery
    from apfjax.report.content import describe
    from apfjax.sweep.outputs import pooled, used_params

    rec = folder / "trajectories.rrd"
    if "trajectories.rrd" not in manifest.outputs:
        why = ("no recording: the sweep ran with --trajectories none (or RERUN=off), so no run was logged" if not rec.exists()
               else "trajectories.rrd is not one of this sweep's outputs")
        return {"settings": [], "note": f"No drawings: {why}."}, set(), lambda found: None
    RunFolder(folder).verified(manifest, "trajectories.rrd")
    recording = gallery.Recording(rec, names)
    failures = sorted(((r["grid_index"], r["runs"] - int(round(r["success_rate"] * r["runs"]))) for r in pooled(rows)),
                      key=lambda t: (-t[1], t[0]))
    failures = [f for f in failures if f[1] > 0]
    chosen, logged = gallery.pick(failures, recording.runs_of)
    swept = [a.name for a in spec.grid]
    failed_at = dict(failures)
    runs_at = {r["grid_index"]: r["runs"] for r in pooled(rows)}
    settings = []
    for g, runs in chosen:
        point = used_params(spec.grid_point(g))
        params = ", ".join(f"{k}={describe(point[k])}" for k in dict.fromkeys(["variant", *swept]) if point.get(k) is not None)
        logged_failed = sum(1 for (gg, _), r in logged.items() if gg == g and r.status != "reached")
        drawings = []
        for run in runs:
            caption = f"{names[run.scenario_index]} #{run.scenario_index}: {run.status} after {len(run.path) - 1} steps"
            drawings.append({"status": run.status, "caption": caption,
                             "svg": gallery.svg(recording.scene(run.scenario_index), run, f"{caption} ({params})")})
        settings.append({"grid_index": g, "title": f"grid point {g}: {params}: {failed_at[g]:,} of {runs_at[g]:,} runs failed"
                         f"; the recording logged {logged_failed} of the failed runs, {len(drawings)} drawn", "drawings": drawings})
    if settings:
        note = (f"Failed runs of the {len(settings)} grid points with the most failures, up to {gallery.PER_SETTING} drawings each "
                "(collided and timed-out runs in turn); a grid point whose drawings would repeat an earlier one's is passed over. "
                "The drawings are the runs the recording logged: up to its --trajectories count per grid point, failures first "
                "by scenario index. Hover a drawing for its parameters.")
    elif not failures:
        note = "No drawings: every run reached its goal."
    else:
        note = "No drawings: the recording logs no failed run."

    def check(found: dict) -> None:
        for key, run in logged.items():
            status, steps = found.get(key, (None, None))
            if run.differs:
                continue
            if status != run.status or steps + 1 != len(run.path):
                raise InputError(f"does not hold the runs results.parquet lists (grid point {key[0]}, scenario {key[1]}: the recording says "
                                 f"{run.status} in {len(run.path) - 1} steps, the table {status} in {steps} steps)", source=str(rec))

    return {"settings": settings, "note": note}, set(logged), check


def _comparisons(folder: Path, manifest: Manifest, spec) -> list:
    from apfjax.files import sha256_file
    from apfjax.report import content

    out = []
    recorded = manifest.compare_outputs
    for name in manifest.files:
        m = COMPARE_CSV.fullmatch(name)
        path = folder / name
        if not m:
            continue
        label = name.rpartition("/")[0]
        if not path.is_file():
            out.append({"name": label, "a": "?", "b": "?", "error": f"left out: {path} is missing (apfjax compare wrote it; run it again)",
                        "panels": [], "table": None})
            continue
        try:
            if name in recorded and sha256_file(path) != recorded[name]:
                raise InputError("changed since apfjax compare wrote it (its SHA-256 is not the one in manifest.json); run apfjax compare "
                                 "again", source=str(path))
            columns, rows = content.read_compare_csv(path)
            out.append(content.comparison_panels(spec, folder, label, columns, rows))
        except InputError as exc:
            out.append({"name": label, "a": "?", "b": "?", "error": f"left out: {exc}", "panels": [], "table": None})
    return out


def _sensitivity(folder: Path, manifest: Manifest, spec) -> dict | None:
    """A design sweep's sensitivity section: the rows of sensitivity.csv and its chart
    (base64), verified against the manifest; {"error": ...} for a changed or missing file;
    {} before ``apfjax sensitivity`` ran; None for a sweep without a design."""
    import base64
    import csv

    from apfjax.files import sha256_file

    if spec.design is None:
        return None
    names = ("sensitivity.csv", "sensitivity.png")
    if not all(n in manifest.analysis_outputs for n in names):
        return {}
    for name in names:
        path = folder / name
        if not path.is_file() or sha256_file(path) != manifest.analysis_outputs[name]:
            return {"error": f"left out: {path} is missing or changed since apfjax sensitivity wrote it; run it again"}
    with open(folder / names[0], newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {"rows": rows, "png": base64.b64encode((folder / names[1]).read_bytes()).decode("ascii")}


def _further(folder: Path, has_recording: bool) -> str:
    rec = ("<p><code>apfjax view DIR</code> opens <code>trajectories.rrd</code> in the Rerun viewer (it needs a display), or "
           "<code>rerun DIR/trajectories.rrd</code> where <code>rerun-sdk</code> is installed, or <code>rerun --web-viewer DIR/trajectories.rrd</code> "
           "in a browser. Its scene view shows every logged run over its scene (hover a path for its scenario and parameters), the "
           "<code>step</code> timeline moves the robots, and a plot shows w2 over the steps.</p>" if has_recording else
           "<p>This sweep has no recording; <code>apfjax sweep ... --trajectories N</code> logs N runs per grid point.</p>")
    return (rec + "<p>The tables: <code>pyarrow.parquet.read_table(\"DIR/results.parquet\")</code> (or pandas' <code>read_parquet</code>), "
            "<code>summary.csv</code> in any spreadsheet. <code>apfjax compare DIR --axis AXIS</code> pairs the runs at two values of an axis "
            "scene by scene; <code>apfjax report DIR</code> writes this page again (with the comparisons made since).</p>"
            f"<p>Files in <code>{html.escape(_name(folder))}/</code>:</p>")


def _files(folder: Path, manifest: Manifest) -> list:
    names = [n for n in manifest.files if n != LOCK]
    out = []
    heatmaps = [n for n in names if n.startswith("heatmaps/")]
    for n in names:
        if n.startswith("heatmaps/") or not ((folder / n).is_file() or n == REPORT):  # the page lists itself before it exists
            continue
        note = FILE_NOTES.get(n) or ("a comparison's table: apfjax compare" if n.endswith("compare.csv") else
                                     "a difference heatmap: apfjax compare" if n.startswith("compare/") else "")
        out.append((n, "this page" if n == REPORT else _size(folder / n), note))
    there = [n for n in heatmaps if (folder / n).is_file()]
    if there:
        total = sum((folder / n).stat().st_size for n in there)
        out.append(("heatmaps/", f"{total / 1e6:.1f} MB", f"{len(there)} heatmap images" + (f" (of the {len(heatmaps)} the sweep wrote)"
                    if len(there) < len(heatmaps) else "") + ", one per map of the Heatmaps section"))
    kept = [r for r in manifest.chunks.done if (folder / r.file).is_file()]
    if kept:
        out.append(("chunks/", f"{len(kept)} files", "the finished chunks, kept for --resume"))
    return out


def gather(folder, *, manifest: Manifest | None = None) -> dict:
    """Everything the page shows, from finished run folder ``folder`` (read and verified).
    InputError (naming the file and field) for a folder that is not a finished apfjax sweep."""
    import pyarrow as pa

    from apfjax import __version__
    from apfjax.report import assets, content
    from apfjax.sweep import binning
    from apfjax.sweep.outputs import summarise
    from apfjax.sweep.spec import load_sweep

    run_folder = folder if isinstance(folder, RunFolder) else RunFolder(folder)
    folder = run_folder.path
    if manifest is None:
        manifest = run_folder.finished()
    sweep_file = run_folder.verified(manifest, "sweep.toml")
    results = run_folder.verified(manifest, "results.parquet")
    spec = load_sweep(sweep_file, files_must_exist=False)
    check_results(results, spec, manifest)
    S = manifest.scenarios
    try:
        rows = summarise(results, spec)
        map_rows = binning.map_rows(results, spec, rows)
        names = _first_names(results, S)
        if len(names) != S:
            raise InputError(f"holds {len(names)} scenarios, not the {S} manifest.json says", source=str(results))
        gallery, wanted, check = _gallery(folder, manifest, spec, rows, names, S)
        scan = content.scan_results(results, spec, S, wanted)
        check(scan["found"])
        dist = content.distributions(results, spec, scan)
    except (pa.ArrowException, OSError, KeyError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"cannot be read as the sweep's results table ({str(exc).splitlines()[0][:160]})", source=str(results)) from None
    v = assets.versions()
    generated = (f"Written by apfjax {__version__} on {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC from the run folder "
                 f"{_name(folder)}/ (sweep finished {manifest.finished or '?'}); charts by Vega-Lite {v['vega-lite']} "
                 f"(Vega {v['vega']}, inlined: the page needs no network).")
    return {
        "overview": content.overview(spec, manifest, rows, folder),
        "heatmaps": content.heatmap_panels(spec, map_rows),
        "table": content.summary_table(spec, rows),
        "distributions": dist,
        "gallery": gallery,
        "comparisons": _comparisons(folder, manifest, spec),
        "sensitivity": _sensitivity(folder, manifest, spec),
        "further": _further(folder, "trajectories.rrd" in manifest.outputs),
        "files": _files(folder, manifest),
        "generated": generated,
        "bundle": assets.vega_bundle(),
    }


def write_report(folder) -> tuple[Path, dict]:
    """Write ``report.html`` into finished run folder ``folder`` (a path, or a
    :class:`~apfjax.run_folder.RunFolder`; one this process holds, as the sweep's, is
    written under the lock it holds, any other is locked for the write). Returns (path,
    {"bytes", "seconds"})."""
    from apfjax.files import sha256_bytes, write_bytes
    from apfjax.manifest import ReportEntry
    from apfjax.report.page import render

    t = time.perf_counter()
    run_folder = folder if isinstance(folder, RunFolder) else RunFolder(folder)
    folder = run_folder.path
    held = run_folder.held
    run_folder.finished(unlocked=not held)  # refused before the lock is taken (a missing folder gets no lock file)
    try:
        run_folder.lock()
    except InputError as exc:
        raise InputError(exc.detail, source=exc.source) from None
    try:
        manifest = run_folder.read()  # again, under the lock
        if manifest is None or not manifest.complete:
            raise InputError("changed while apfjax report waited for it; run apfjax report again", source=str(folder))
        run_folder.check_listed(manifest, REPORT, REPORT_ADVICE)
        report = gather(run_folder, manifest=manifest)
        if REPORT not in manifest.files:
            manifest = run_folder.save(manifest.with_files([REPORT]))  # listed before written
            report["files"] = _files(folder, manifest)
        data = render(report).encode("utf-8")
        write_bytes(folder / REPORT, data)
        seconds = round(time.perf_counter() - t, 4)
        kept = manifest.report.extra if manifest.report is not None else {}  # unknown fields are kept, as everywhere
        run_folder.save(dataclasses.replace(manifest, report=ReportEntry(sha256_bytes(data), len(data), seconds, kept)))
    finally:
        if not held:
            run_folder.release()
    return folder / REPORT, {"bytes": len(data), "seconds": seconds}
