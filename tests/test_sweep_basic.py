"""A first check of `tdstar.sweep` (issue 4 is still open; its full test list is
not here yet): a continuation sweep equals independent solves."""

import os
import sys

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import tdstar

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "examples"))
from chaplygin_obstacle import lower_right_path, obstacle_problem  # noqa: E402


def test_continuation_sweep_equals_independent_solves():
    bvp = obstacle_problem()
    start = tdstar.solve(bvp, {"kappa": 0.5}, guess=lower_right_path,
                         root_finder=optx.Dogleg(rtol=1e-10, atol=1e-10))
    kappas = jnp.linspace(0.5, 0.3, 5)
    swept = tdstar.sweep(bvp, {"kappa": kappas}, guess=start)
    assert np.asarray(swept.converged).all()
    for i, kappa in enumerate(kappas):
        alone = tdstar.solve(bvp, {"kappa": kappa}, guess=start)
        np.testing.assert_allclose(swept.cost[i], alone.cost, rtol=1e-10)
        np.testing.assert_allclose(swept.zs[i], alone.zs, rtol=0, atol=1e-8)
