"""The Python API refuses values of the wrong type as the command line and sweep files do:
one :class:`InputError` naming the call and the argument, never a silent conversion
(True to 1.0, "1.5" to 1.5, a radius of 0.5 to 0), a bare ValueError or a MemoryError.
Nothing here compiles: every check comes before the work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import apfjax
from apfjax import planner
from apfjax.errors import InputError
from apfjax.scenarios import ScenarioBatch

PAPER = apfjax.paper_cases()


def _message(call, *args, **kw) -> str:
    with pytest.raises(InputError) as info:
        call(*args, **kw)
    assert len(str(info.value).splitlines()) == 1
    return str(info.value)


BAD_PARAMS = [  # (Params keywords, the message after "Params: ")
    (dict(sigma="1.5"), "sigma: must be a number, got '1.5'"),
    (dict(sigma=True), "sigma: must be a number, got True"),
    (dict(lam=np.bool_(True)), "lam: must be a number, got np.True_"),
    (dict(sigma=1 + 1j), "sigma: must be a number, got (1+1j)"),
    (dict(sigma=np.complex128(1 + 1j)), "sigma: must be a number"),
    (dict(w2=np.array([100.0 + 1j, 300.0])), "w2: must be a number"),
    (dict(w2=np.array(["100", "300"])), "w2: must be a number"),
    (dict(kappa=np.array([True, True])), "kappa: must be a number"),
    (dict(sigma=[0.5, True]), "sigma: must be a number, got [0.5, True]"),
    (dict(sigma=[0.5, "1.0"]), "sigma: must be a number"),
    (dict(sigma=np.array([0.5, "x"], dtype=object)), "sigma: must be a number"),
    (dict(sigma=None), "sigma: must be a number, got None"),
    (dict(K=120.0), "K: must be an integer"),
    (dict(K=True), "K: must be an integer"),
    (dict(K="120"), "K: must be an integer"),
    (dict(restore=np.array(["reset"])), "restore: must be one of"),
    (dict(restore=b"reset"), "restore: must be one of"),
    (dict(variant=["adaptive"]), "variant: must be one of"),
    (dict(collision_check=np.array("swept")), "collision_check: must be one of"),
]


@pytest.mark.parametrize("change,words", BAD_PARAMS, ids=range(len(BAD_PARAMS)))
def test_params_of_the_wrong_type_are_refused(change, words):
    assert _message(apfjax.Params(**change).validate).startswith(f"Params: {words}")


def test_params_of_the_wrong_type_are_refused_by_rollout_before_any_work():
    message = _message(apfjax.rollout, PAPER, params=apfjax.Params(sigma="1.5"))
    assert message.startswith("rollout: params.sigma: must be a number, got '1.5'")


@pytest.mark.parametrize("value", [
    2, 1.5, np.float32(0.5), np.int64(2), np.array(0.75), jnp.float32(0.5),  # scalars
    [0.5, 1.0], (0.5, 1, np.float64(2.0)), np.array([0.5, 1.0]), np.arange(1, 4), jnp.array([0.5, 2.0]),  # grid axes
    np.array([0.5, 1.0], dtype=object),
])
def test_real_numbers_and_arrays_of_them_validate(value):
    assert apfjax.Params(sigma=value).validate().sigma is value


def test_a_batched_grid_validates_and_its_checks_stay_per_value():
    grid = apfjax.Params(sigma=np.linspace(0.5, 2.0, 4), w2=jnp.array([50.0, 100.0, 200.0, 400.0]), K=np.int64(36),
                         restore=np.str_("gradual"))
    assert grid.validate().grid_size == 4
    assert "sigma: must be in (0, inf), got 0" in _message(grid.replace(sigma=np.array([1.0, 0.0, 2.0, 3.0])).validate)


@pytest.mark.parametrize("K,words", [
    (2.5, "got 2.5"), (120.0, "got 120.0"), (True, "got True"), ("120", "got '120'"), (None, "got None"),
    (0, "got 0"), (2, "got 2"), (-4, "got -4"), (10**9, "got 1000000000"), (100_001, "got 100001"),
])
def test_heading_table_takes_an_integer_K_in_the_params_range(K, words):
    message = _message(apfjax.heading_table, K)
    assert message.startswith("heading_table: K: must be an integer in [3, 100,000]") and words in message, message


def test_heading_table_takes_numpy_integers():
    assert np.array_equal(apfjax.heading_table(np.int64(36)), apfjax.heading_table(36))
    assert apfjax.heading_table(3).shape == (3, 2)


@pytest.mark.parametrize("dtype", ["int32", np.int64, np.dtype("int8"), "float16", np.float16, "bool", bool, None, "f4",
                                   jnp.bfloat16, "complex64", "nonsense", 32])
def test_batch_refuses_dtypes_the_planner_does_not_compute_in(dtype):
    message = _message(PAPER.batch, dtype)
    assert message.startswith("Scenarios.batch: dtype: must be 'float32' or 'float64', got "), message


@pytest.mark.parametrize("dtype,want", [("float32", np.float32), ("float64", np.float64), (np.float32, np.float32),
                                        (np.dtype("float64"), np.float64), (jnp.float32, np.float32)])
def test_batch_casts_to_a_working_dtype(dtype, want):
    with jax.enable_x64(want is np.float64):
        batch = PAPER.batch(dtype)
    assert batch.robot_radius.dtype == want and batch.obstacle_mask.dtype == bool
    assert np.array_equal(np.asarray(batch.robot_radius), PAPER.robot_radius.astype(want))


def _one_scenario() -> ScenarioBatch:
    """PAPER's first scenario without its batch axis, as NumPy arrays."""
    return ScenarioBatch(**{f: np.asarray(getattr(PAPER, f))[0] for f in ScenarioBatch._fields})


BAD_MAX_STEPS = [(0, "got 0"), (-3, "got -3"), (2.5, "got 2.5"), (True, "got True"), (np.bool_(True), "got np.True_"),
                 ("100", "got '100'"), (None, "got None"), (np.float64(10.0), "got np.float64(10.0)")]


@pytest.mark.parametrize("max_steps,words", BAD_MAX_STEPS, ids=range(len(BAD_MAX_STEPS)))
def test_simulate_takes_a_positive_integer_max_steps(max_steps, words):
    message = _message(apfjax.simulate, _one_scenario(), apfjax.Params(), max_steps=max_steps)
    assert message.startswith("simulate: max_steps: must be an integer >= 1") and words in message, message


def test_simulate_max_steps_has_the_command_lines_upper_bound():
    message = _message(apfjax.simulate, _one_scenario(), apfjax.Params(), max_steps=10**9)
    assert message == "simulate: max_steps: 1,000,000,000 steps is outside [1, 1,000,000]"


@pytest.mark.parametrize("call,name", [(planner.simulate_batch, "simulate_batch"), (planner.simulate_runs, "simulate_runs")])
def test_the_batched_simulations_take_a_positive_integer_max_steps(call, name):
    batch = PAPER.batch("float32")
    for bad in (0, True, 3.0):
        assert _message(call, batch, apfjax.Params().as_arrays("float32"), max_steps=bad).startswith(
            f"{name}: max_steps: must be an integer >= 1")


def test_rollout_takes_a_positive_integer_max_steps():
    for bad in (0, True, np.bool_(True), 2.5):
        assert _message(apfjax.rollout, PAPER, max_steps=bad).startswith("rollout: max_steps: must be an integer >= 1")


def test_simulate_traces_with_a_numpy_integer_max_steps():
    _, traces = jax.eval_shape(lambda sc: apfjax.simulate(sc, apfjax.Params(), max_steps=np.int64(7)), _one_scenario())
    assert traces.position.shape == (8, 2) and traces.heading.shape == (7,)
