"""One SweepOptions drives run_sweep, prepare_sweep and dry_run; its recorder and executor
are checked against their protocols before anything is written."""

from __future__ import annotations

import pytest

from apfjax.errors import InputError
from apfjax.recording import sweep_recorder
from apfjax.sweep.executors import LocalExecutor
from apfjax.sweep.options import Executor, Recorder, SweepOptions
from apfjax.sweep.runner import run_sweep
from apfjax.sweep.sizing import prepare_sweep
from apfjax.sweep.spec import load_sweep
from tests.helpers import TINY


@pytest.fixture()
def spec(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return load_sweep(path)


def test_the_shipped_recorder_and_executor_meet_their_protocols():
    assert isinstance(sweep_recorder(3, log=lambda _: None), Recorder)
    assert isinstance(LocalExecutor(), Executor)
    assert not isinstance(lambda *a, **k: None, Recorder) and not isinstance(object(), Executor)


@pytest.mark.parametrize("changes,field", [
    ({"recorder": lambda *a, **k: None}, "recorder"),
    ({"executor": object()}, "executor"),
    ({"resume": True, "force": True}, "resume"),
    ({"dpi": 5}, "dpi"),
    ({"dpi": 200.0}, "dpi"),
    ({"chunk_runs": 0}, "chunk_runs"),
    ({"figure_format": "jpg"}, "figure_format"),
    ({"dtype": "float16"}, "dtype"),
])
def test_impossible_options_are_refused_before_anything_is_written(spec, tmp_path, changes, field):
    out = tmp_path / "out"
    for call in (lambda: run_sweep(spec, out, **changes), lambda: prepare_sweep(spec, out, SweepOptions(**changes))):
        with pytest.raises(InputError) as err:
            call()
        assert err.value.field == field, str(err.value)
    assert not out.exists()


def test_an_unknown_option_names_the_options_class(spec, tmp_path):
    with pytest.raises(TypeError, match="SweepOptions"):
        run_sweep(spec, tmp_path / "out", record=sweep_recorder(3))
    assert not (tmp_path / "out").exists()


def test_keywords_change_the_options_given(spec, tmp_path):
    base = SweepOptions(chunk_runs=8, progress=False)
    ready = prepare_sweep(spec, tmp_path / "out", base, chunk_runs=16)
    assert ready.layout.chunk_runs == 16 and base.chunk_runs == 8  # the options given are not changed
    assert prepare_sweep(spec, tmp_path / "out", base).layout.chunk_runs == 8
