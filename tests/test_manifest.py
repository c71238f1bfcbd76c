"""The typed manifest and the run folder object: what a real sweep writes reads back
unchanged, unknown fields survive, newer formats and damaged fields are refused by name,
and a folder is written only under its lock."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest

from apfjax.errors import InputError
from apfjax.manifest import FORMAT_VERSION, ChunkEntry, Manifest
from apfjax.run_folder import RunFolder


def _json(folder) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def test_a_finished_sweeps_manifest_reads_back_exactly(tiny):
    _, out, _ = tiny
    data = _json(out)
    m = RunFolder(out).read()
    assert m.complete and m.scenarios * m.grid_points == m.runs == 48
    assert m.chunks.total == len(m.chunks.done) == 6 and all(isinstance(c, ChunkEntry) for c in m.chunks.done)
    assert m.reference is not None and m.report is not None and "results.parquet" in m.outputs
    assert m.to_json() == data  # every field, in the values the sweep wrote
    assert Manifest.from_json(m.to_json(), "again") == m
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.complete = False
    with pytest.raises(TypeError):
        m.outputs["results.parquet"] = "0" * 64  # read-only tables too


def test_fields_this_apfjax_does_not_know_survive_a_resume(tiny, tmp_path):
    from apfjax.sweep.runner import run_sweep
    from apfjax.sweep.spec import load_sweep

    path, ref, _ = tiny
    out = shutil.copytree(ref, tmp_path / "out")
    data = _json(out)
    data["chunks"]["done"] = data["chunks"]["done"][:3]  # three chunks to compute again
    data["complete"] = False
    data["written_by_a_newer_tool"] = {"note": "kept"}
    data["sessions"][0]["host_note"] = "kept too"
    (out / "manifest.json").write_text(json.dumps(data))
    outcome = run_sweep(load_sweep(path), out, resume=True, progress=False, log=lambda _: None)
    after = _json(out)
    assert outcome.computed and after["complete"] and len(after["chunks"]["done"]) == 6
    assert after["written_by_a_newer_tool"] == {"note": "kept"} and after["sessions"][0]["host_note"] == "kept too"
    assert len(after["sessions"]) == 2 and after["sessions"][1]["resumed"] and after["sessions"][1]["chunks_computed"] == 3
    assert outcome.manifest == RunFolder(out).read()


@pytest.mark.parametrize("change,field", [
    ({"format_version": FORMAT_VERSION + 1}, "newer apfjax"),
    ({"format_version": "1"}, "format_version"),
    ({"complete": "yes"}, "complete"),
    ({"files": ["ok.txt", "/etc/passwd"]}, "files[1]"),
    ({"runs": 0}, "runs"),
    ({"scenarios": None}, "scenarios"),
    ({"devices": "cpu"}, "devices"),
    ({"versions": {"jax": 10}}, "versions"),
    ({"timings": {"kernel_s": float("nan")}}, "timings.kernel_s"),
    ({"timings": [1, 2]}, "timings"),
    ({"sessions": [{"started": "x", "resumed": "no"}]}, "sessions[0].resumed"),
    ({"sessions": [{"started": "x", "chunks_computed": -1}]}, "sessions[0].chunks_computed"),
    ({"outputs": {"results.parquet": "abc"}}, "outputs.results.parquet"),
    ({"outputs": {"../x": "0" * 64}}, "outputs"),
    ({"compare_outputs": {"compare/x/compare.csv": 5}}, "compare_outputs.compare/x/compare.csv"),
    ({"reference": {"sha256": "0" * 64}}, "reference"),
    ({"report": {"sha256": "0" * 64, "bytes": -1}}, "report"),
    ({"max_steps": 2.5}, "max_steps"),
    ({"execution": "local"}, "execution"),
])
def test_a_damaged_field_is_named(tiny, change, field):
    _, out, _ = tiny
    data = {**_json(out), **change}
    with pytest.raises(InputError) as err:
        Manifest.from_json(data, out / "manifest.json")
    message = str(err.value)
    assert field in message and "manifest.json" in message and len(message.splitlines()) == 1, message


@pytest.mark.parametrize("chunks,field", [
    ({"shape": [0, 3]}, "chunks.shape"),
    ({"file_pattern": "../{index}.parquet"}, "chunks.file_pattern"),
    ({"runs_per_chunk": True}, "chunks.runs_per_chunk"),
    ({"done": [{"index": 0, "sha256": "0" * 64, "rows": 8, "grid": [2, 1], "scenarios": [0, 8]}]}, "chunks.done[0].grid"),
])
def test_a_damaged_chunk_table_is_named(tiny, chunks, field):
    _, out, _ = tiny
    data = _json(out)
    data["chunks"] = {**data["chunks"], **chunks}
    with pytest.raises(InputError, match=field.replace("[", r"\[").replace("]", r"\]")):
        Manifest.from_json(data, out / "manifest.json")


def test_a_folder_is_written_only_under_its_lock(tiny, tmp_path):
    _, ref, _ = tiny
    folder = RunFolder(shutil.copytree(ref, tmp_path / "out"))
    m = folder.read()
    before = (folder.path / "manifest.json").read_bytes()
    for write in (lambda: folder.save(m), lambda: folder.remove_owned(m), lambda: folder.remove_stale_temporaries(m)):
        with pytest.raises(RuntimeError, match="lock"):
            write()
    assert (folder.path / "manifest.json").read_bytes() == before
    with folder:
        assert folder.held
        other = RunFolder(folder.path)
        with pytest.raises(InputError, match="in use by another apfjax process"):
            other.check_unlocked()
        saved = folder.save(m.with_files(["notes/extra.txt"]))
    assert not folder.held and RunFolder(folder.path).read() == saved and "notes/extra.txt" in saved.files


def test_changes_are_new_records(tiny):
    _, out, _ = tiny
    m = RunFolder(out).read()
    done = m.done
    fewer = m.with_done({i: done[i] for i in (0, 2)})
    assert [c.index for c in fewer.chunks.done] == [0, 2] and len(m.chunks.done) == 6
    assert m.with_files(["a", "a"]).files[-1] == "a" and m.with_files(["a"]).without_files(["a"]).files == m.files
    assert m.recorded_sha256("reference.parquet") == m.reference.sha256 and m.recorded_sha256("nothing") is None
