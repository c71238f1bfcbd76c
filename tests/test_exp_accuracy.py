"""The float32 exp the adaptive obstacle term uses, within the bound docs/numerics.md states."""

import jax
import jax.numpy as jnp
import numpy as np

from apfjax import potentials


def test_the_obstacle_terms_exp_is_within_its_stated_error_over_the_range_it_is_used_on():
    # w2cur * exp(-x) at w2cur = 1 for every exponent x from -88 (inside an obstacle's
    # field) to 87 (where the float32 result is still a normal number), densely sampled.
    term = jax.jit(potentials.adaptive_obstacle)
    x = np.concatenate([np.linspace(-88.0, 87.0, 4_000_001), np.linspace(-1.0, 1.0, 200_001)]).astype(np.float32)
    got = np.asarray(term(x, jnp.float32(1.0))).astype(np.float64)
    want = np.exp(-x.astype(np.float64))
    relative = np.abs(got - want) / want
    assert relative.max() < 1e-7, float(relative.max())
    # Exactly zero far away and with no obstacle (x = +inf), and at w2cur = 0.
    assert np.asarray(term(np.array([np.inf, 200.0], np.float32), jnp.float32(1.0))).tolist() == [0.0, 0.0]
    assert np.asarray(term(np.array([-5.0, np.inf], np.float32), jnp.float32(0.0))).tolist() == [0.0, 0.0]
