"""One metric schema: names, kernel dtypes, RolloutResult fields and Parquet column types
all follow apfjax.metrics.Metrics, so a reordered or new field cannot get a wrong type."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pytest

import apfjax
from apfjax import kernels, metrics, planner
from apfjax.generators import generate
from apfjax.sweep import chunks

pytestmark = pytest.mark.slow  # compiles both kernels: left out of the quick loop

# The Parquet columns as docs/run-folders.md documents them; a change here is a format change.
DOCUMENTED = {
    "status": pa.string(), "steps": pa.int32(), "path_length": pa.float64(), "path_ratio": pa.float64(),
    "min_clearance": pa.float64(), "stall_events": pa.int32(), "final_distance": pa.float64(), "turning": pa.float64(),
    "max_cut": pa.float64(), "cut_steps": pa.int32(),
}


def test_every_place_takes_the_names_from_the_definition():
    assert apfjax.METRIC_NAMES == metrics.METRIC_NAMES == metrics.Metrics._fields
    assert tuple(metrics.METRIC_KINDS) == metrics.Metrics._fields
    assert tuple(chunks.METRIC_TYPES) == metrics.Metrics._fields
    fields = [f.name for f in dataclasses.fields(apfjax.RolloutResult)]
    assert fields[-len(apfjax.METRIC_NAMES):] == list(apfjax.METRIC_NAMES)
    assert chunks.METRIC_TYPES == DOCUMENTED


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_column_types_match_what_the_kernel_computes(dtype):
    """The derived Arrow schema against jax.eval_shape of the sweep kernel's output."""
    sc = generate("random", {"count": 3, "seed": 1})
    params = apfjax.Params(sigma=np.array([0.5, 1.0]))
    with jax.enable_x64(dtype == "float64"):
        kernel = functools.partial(kernels.simulate_queue, max_steps=4, lanes=4)
        out = jax.eval_shape(kernel, sc.batch(dtype), params.as_arrays(dtype))
        plain = jax.eval_shape(functools.partial(planner.simulate_batch, max_steps=4, trajectories=False, grid=True),
                               sc.batch(dtype), params.as_arrays(dtype))[0]
    assert isinstance(out, metrics.Metrics) and isinstance(plain, metrics.Metrics)
    assert [m.dtype for m in out] == [m.dtype for m in plain] == list(metrics.metric_dtypes(dtype))
    for name, computed in zip(metrics.METRIC_NAMES, out):
        column = chunks.METRIC_TYPES[name]
        if metrics.METRIC_KINDS[name] == "code":
            assert computed.dtype == jnp.int32 and column == pa.string(), name
        elif computed.dtype == jnp.int32:
            assert column == pa.int32(), name
        else:
            assert jnp.issubdtype(computed.dtype, jnp.floating) and column == pa.float64(), name


def test_a_metric_of_the_wrong_dtype_is_an_error():
    """What a reordered or mistyped field would do: the kernel's check names the metric."""
    good = metrics.metric_dtypes("float32")
    values = metrics.Metrics(*(jax.ShapeDtypeStruct((3,), d) for d in good))
    assert metrics.check_dtypes(values, "float32") is values
    swapped = values._replace(steps=values.path_length, path_length=values.steps)
    with pytest.raises(TypeError, match="'steps'"):
        metrics.check_dtypes(swapped, "float32")


def test_table_columns_have_the_derived_types(random_scenarios):
    sc = random_scenarios.subset(range(5))
    params = apfjax.Params(sigma=np.array([0.5, 1.0]))
    out = kernels.simulate_queue_jit(sc.batch("float32"), params.as_arrays("float32"), max_steps=30, lanes=4)
    flat = {name: np.asarray(v).reshape(-1) for name, v in out._asdict().items()}
    flat["grid_index"] = np.repeat(np.arange(2, dtype=np.int32), 5)
    flat["scenario_index"] = np.tile(np.arange(5, dtype=np.int32), 2)
    table = chunks.metrics_table(flat)
    assert table.schema == pa.schema([("grid_index", pa.int32()), ("scenario_index", pa.int32()), *DOCUMENTED.items()])
    assert set(table.column("status").to_pylist()) <= set(apfjax.STATUS_NAMES)
