"""Writing a comparison: ``compare.csv`` and the difference heatmaps, into a folder.

**Outputs**: ``compare.csv`` (one row per matched pair of settings and measure, then the
pooled rows), difference heatmaps ``difference_MEASURE_....png`` over the sweep's
heatmap axes (one per measure and combination of the other parameters that vary), and a
printed table (:func:`apfjax.compare.text.format_report`). In an apfjax run folder (the
default ``DIR/compare/NAME/``, or any ``--out`` inside one) the folder's lock is held
while writing and every file is listed in its manifest before it is written, so that a
later ``apfjax sweep --force`` removes exactly these files (and the folders left empty).
Outside every run folder, ``compare.json`` lists the files apfjax compare wrote there.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from pathlib import Path

from apfjax.compare.figures import draw_figure, heatmaps_of
from apfjax.compare.reading import run_folder_manifest
from apfjax.compare.statistics import Comparison
from apfjax.errors import InputError
from apfjax.run_folder import MANIFEST, owning_run_folder

CSV = "compare.csv"
MARKER = "compare.json"  # in an --out folder outside any run folder: the files apfjax compare wrote there
MARKER_FORMAT = "apfjax-compare"
STAT_COLUMNS = ("n", "value_a", "value_b", "difference", "diff_ci_low", "diff_ci_high", "only_a", "only_b", "p", "p_holm")
ROW_LABELS = ("group", "a", "b", "measure", "test")  # the first columns of compare.csv
# The names compare writes into a folder: only these are ever replaced or removed there.
OWN_NAME = re.compile(r"compare\.csv|difference(_[A-Za-z0-9._=-]*)?\.png")
# A run folder's report shows the comparisons written here (relative to the folder).
REPORTED_CSV = re.compile(r"compare/([^/]+(?:/[^/]+)*)/compare\.csv")


@dataclasses.dataclass
class Written:
    folder: Path
    csv: Path
    figures: list
    owner: Path | None  # the run folder whose manifest lists the files
    left: list  # files of an earlier compare in an out folder outside any run folder, not written this time



def write(comp: Comparison, out=None) -> Written:
    """Write ``compare.csv`` and the difference heatmaps into ``out`` (default: the
    comparison's folder, ``DIR/compare/AXIS``). Inside an apfjax run folder: under its
    lock, each file listed in its manifest before it is written; files an earlier compare
    wrote there that this one does not are removed (and unlisted)."""
    from apfjax.files import make_folder

    if out is None and comp.folder is None:
        raise InputError("is needed to compare two folders (where compare.csv and the heatmaps go)", source="command line",
                         field="--out")
    if out is not None and not str(out).strip():
        raise InputError("is empty; name the folder for compare.csv and the heatmaps", source="command line", field="--out")
    out = Path(out) if out is not None else comp.folder
    owner = owning_run_folder(out)
    if owner is not None and comp.sources and not any(_same_folder(owner[0].path, f) for f in comp.sources):
        raise InputError(f"is inside the apfjax run folder {owner[0].path}, which this comparison does not compare; a comparison goes "
                         "into a folder it compares or outside every run folder", source=str(out), field="--out")
    _check_destination(out, owner)
    figures = heatmaps_of(comp)
    names = [CSV, *(f.name for f in figures)]
    if owner is None:
        ours = _marked(out)
        foreign = sorted(p.name for p in out.iterdir() if p.name in (*names, MARKER) and p.name not in ours) if out.is_dir() else []
        if foreign:
            raise InputError(f"holds {', '.join(foreign[:3])}, which apfjax compare did not write there (no {MARKER} lists "
                             "it); choose another --out", source=str(out), field="--out")
        made = _missing_folders(out)
        make_folder(out, "--out")
        try:
            _mark(out, sorted({*ours, *names}))  # listed before written
            left = sorted(p.name for p in out.iterdir() if p.is_file() and OWN_NAME.fullmatch(p.name) and p.name not in names)
            _write_files(comp, out, figures)
        except BaseException:
            if made:  # a folder this compare made: nothing of it is left behind
                _remove_made(out, [*names, MARKER], made)
            raise
        return Written(out, out / CSV, [out / f.name for f in figures], None, left)
    run_folder, rel = owner
    folder = run_folder.path
    listed = [f"{rel}/{n}" if rel else n for n in names]
    try:
        run_folder.lock()
    except InputError as exc:
        raise InputError(exc.detail, source=exc.source) from None
    try:
        read = [m for f, m in zip(comp.sources, comp.manifests) if _same_folder(folder, f)]
        if read:  # the sweep compared must still be the one there: a sweep --force in between makes this stale
            manifest = run_folder.confirm_same(read[0], "compare")
        else:
            manifest = run_folder_manifest(folder)  # again, under the lock
        if manifest is None:
            raise InputError(f"holds no {MANIFEST} any more", source=str(folder))
        earlier = [n for n in manifest.files if n.rpartition("/")[0] == rel and OWN_NAME.fullmatch(n.rpartition("/")[2])]
        manifest = run_folder.save(manifest.with_files(listed))  # listed before written
        made = _missing_folders(out)
        make_folder(out, "--out")
        try:
            _write_files(comp, out, figures)
        except BaseException:
            if made:  # unlisted again, and the folders this compare made removed: as before the command
                _remove_made(out, names, made)
                run_folder.save(manifest.without_files([n for n in listed if n not in earlier]))
            raise
        from apfjax.files import sha256_file

        sums = {n: v for n, v in manifest.compare_outputs.items() if n not in earlier}
        sums.update({n: sha256_file(folder / n) for n in listed})  # verified when read back
        manifest = run_folder.save(dataclasses.replace(manifest, compare_outputs=sums))
        stale = [n for n in earlier if n not in listed]
        for name in stale:
            run_folder.remove_file(name)
        if stale:
            run_folder.save(manifest.without_files(stale))
    finally:
        run_folder.release()
    return Written(out, out / CSV, [out / f.name for f in figures], folder, [])



def _write_files(comp: Comparison, out: Path, figures: list) -> None:
    write_csv(comp, out / CSV)
    for fig in figures:
        draw_figure(comp, fig, out / fig.name)



def _csv_value(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.10g}" if isinstance(v, float) else str(v)



def write_csv(comp: Comparison, path: Path) -> None:
    """``compare.csv``: one row per matched pair of settings and measure (``group`` 0, 1,
    ... the setting; ``measure`` the outcome or metric; ``test`` mcnemar or wilcoxon), then
    a pooled row per measure (``group`` = "pooled", ``test`` = sign, parameters empty)."""
    import csv

    from apfjax.files import atomic_write

    header = [*ROW_LABELS, *comp.columns, *STAT_COLUMNS]
    with atomic_write(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(header)
        for r in [*comp.rows, *comp.pooled]:
            writer.writerow([r["group"], comp.label_a, comp.label_b, r["measure"], r["test"], *(_csv_value(r.get(c)) for c in comp.columns),
                             *(_csv_value(r[c]) for c in STAT_COLUMNS)])



def _check_destination(out: Path, owner) -> None:
    """Refuse (before anything is written) an out folder that is a file, or one reached
    through a link or a file inside an apfjax run folder."""
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", source=str(out), field="--out")
    if owner is None:
        return
    folder, rel = owner[0].path, owner[1]
    if "\\" in rel or "\x00" in rel:
        raise InputError("a folder inside an apfjax run folder needs a plain name (no backslash)", source=str(out), field="--out")
    where = folder
    for part in rel.split("/") if rel else ():
        where = where / part
        if where.is_symlink() or (where.exists() and not where.is_dir()):
            raise InputError(f"{where} is a symbolic link or not a folder; apfjax writes into a run folder only through folders "
                             "it made", source=str(out), field="--out")



def _same_folder(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)



def _missing_folders(out: Path) -> list:
    """``out`` and its parents that do not exist yet, deepest first (what make_folder will make)."""
    return [p for p in (out, *out.parents) if not os.path.lexists(p)]



def _remove_made(out: Path, names: list, made: list) -> None:
    """Remove the files ``names`` this compare wrote into ``out``, a folder it made, then the
    folders ``made`` once empty; never anything else."""
    for name in names:
        path = out / name
        if path.is_file() and not path.is_symlink():
            path.unlink(missing_ok=True)
    for folder in made:
        try:
            folder.rmdir()  # only an empty folder
        except OSError:
            break



def _marked(out: Path) -> set:
    """The files ``out/compare.json`` says apfjax compare wrote (empty without a valid one)."""
    try:
        data = json.loads((out / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return set()
    if not isinstance(data, dict) or data.get("format") != MARKER_FORMAT or not isinstance(data.get("files"), list):
        return set()
    return {n for n in data["files"] if isinstance(n, str) and OWN_NAME.fullmatch(n)} | {MARKER}



def _mark(out: Path, names: list) -> None:
    from apfjax.files import atomic_write

    with atomic_write(out / MARKER) as tmp:
        tmp.write_text(json.dumps({"format": MARKER_FORMAT, "files": names}, indent=1) + "\n")
