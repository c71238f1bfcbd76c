"""the paper's cases (docs/method.md): the paper's three cases give the measured outcomes, in both dtypes."""

import pytest

import apfjax

# (params, adaptive, kappa = 1, traditional overrides) -> expected (status, steps) per case.
DEFAULT = dict()
WIDE = dict(w2=100.0, sigma=2.0, lam=0.1)
TABLE = [
    # adaptive, defaults: reached all three
    (dict(), [("reached", 67), ("reached", 66), ("reached", 76)]),
    (dict(kappa=1.0), [("reached", None), ("timeout", None), ("timeout", None)]),
    (dict(variant="traditional"), [("reached", None), ("timeout", None), ("timeout", None)]),
    (dict(WIDE, restore="gradual"), [("reached", 161), ("reached", 151), ("reached", 127)]),
    (dict(WIDE, restore="gradual", kappa=1.0), [("timeout", None)] * 3),
    (dict(WIDE, variant="traditional", eta=100.0, rho0=5.0), [("timeout", None)] * 3),
    (dict(WIDE, restore="reset"), [("reached", None), ("timeout", None), ("timeout", None)]),
    (dict(WIDE, restore="reset", kappa=1.0), [("timeout", None)] * 3),
]


@pytest.mark.parametrize("dtype,point,expected", [
    pytest.param(dtype, point, expected, marks=() if (dtype == "float64" and row < 4) or row == 0 else pytest.mark.slow)
    for row, (point, expected) in enumerate(TABLE) for dtype in ("float64", "float32")],
    ids=[f"row{row}-{dtype}" for row in range(len(TABLE)) for dtype in ("float64", "float32")])
def test_paper_table(point, expected, dtype):
    result = apfjax.rollout(apfjax.paper_cases(), apfjax.Params(**point), dtype=dtype)
    assert list(result.names) == ["case1", "case2", "case3"]
    assert list(result.status_names) == [status for status, _ in expected]
    for i, (status, steps) in enumerate(expected):
        if steps is not None:
            assert result.steps[i] == steps
        if status == "timeout":  # the step budget decided, not max_steps
            budget = -(-10 * [12.0, 12.0, 8.8][i] // point.get("lam", 0.2))
            assert abs(result.steps[i] - budget) <= 1


def test_case1_is_a_saddle_not_a_trap():
    """Without adaptation the robot still steps off the axis by itself (the paper's cases (docs/method.md))."""
    result = apfjax.rollout(apfjax.paper_cases().subset([0]), apfjax.Params(kappa=1.0), dtype="float64")
    assert result.status_names[0] == "reached"
    assert abs(result.positions[0, :, 1] - 6.0).max() > 0.5
