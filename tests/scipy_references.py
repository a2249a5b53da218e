"""Independent reference values for the sleigh and the obstacle problem: scipy.

scipy's `solve_bvp` (4th-order Lobatto IIIA collocation with residual control) on
Hamilton's equations written out by hand in numpy (`helpers.obstacle_rhs`,
`helpers.sleigh_rhs`: no JAX, no autodiff, no tdstar), with the cost carried as an
eleventh state `c' = L`, `c(0) = 0`, so that `c(1)` is collocated to the same
tolerance as the rest (no quadrature of an interpolant afterwards).

The settings: `tol=1e-8` (scipy's bound on each interval's relative collocation
residual), 101 equally spaced initial nodes, `max_nodes=100000`; each solve ends with
2600-3500 nodes. The error of the values: the same solves at `tol=1e-9` (run this
file: `python tests/scipy_references.py`) change the costs by at most 9e-13 relative
and the initial costates by 1.4e-12 relative to their largest (and tdstar's GL3
on 8 x 32 steps agrees with the costs to 9.5e-13): the values are within about
1e-12 relative of the exact ones, so tests can hold tdstar to 5e-12 (the tightest
here, where tdstar's own error is below 4e-13). (`tol=1e-10` no longer converges:
the mesh outgrows `max_nodes` at round-off.) The tests compute these once per
process (`functools.cache`): about 3 s for the obstacle, 0.1 s for the sleigh.

The guesses are scipy's own, not tdstar's solutions: the obstacle from the path
below-right of the centre (positions `(t + d, t - d)`, `d = 0.3 sin(pi t)`, heading
along the velocity, `y = (theta', |v|)`, zero costates) at kappa = 0.5, then each
kappa from the previous solution resampled on 101 nodes (kappa 0.5, 0.25, 0.1,
0.05, 0.025, 0.01: the README's continuation); the sleigh from the diagonal path
(heading pi/4, `y = (0, sqrt 2)`, zero costates).
"""

import functools as ft

import numpy as np
import scipy.integrate

# (Run as a script, this file's folder is on the path first, as under pytest.)
from helpers import (
    OBSTACLE_END,
    obstacle_rhs,
    obstacle_running_cost,
    OBSTACLE_START,
    sleigh_rhs,
)


TOL = 1e-8
NODES = 101
MAX_NODES = 100000
# The README's table, and the continuation that reaches it from kappa = 0.5.
CONTINUATION = (0.5, 0.25, 0.1, 0.05, 0.025, 0.01)


def lower_right_guess(t, offset=0.3):
    """The path below and to the right of the obstacle, in numpy, zero costates."""
    d = offset * np.sin(np.pi * t)
    dd = offset * np.pi * np.cos(np.pi * t)
    ddd = -offset * np.pi**2 * np.sin(np.pi * t)
    vx, vy, ax, ay = 1 + dd, 1 - dd, ddd, -ddd
    heading = np.arctan2(vy, vx)
    turn = (vx * ay - vy * ax) / (vx**2 + vy**2)
    return np.vstack([t + d, t - d, heading, turn, np.hypot(vx, vy),
                      np.zeros((5, t.size))])


def diagonal_guess(t):
    """Straight along the diagonal, heading pi/4, speed sqrt 2, zero costates."""
    one = np.ones_like(t)
    return np.vstack([t, t, np.pi / 4 * one, 0 * one, np.sqrt(2.0) * one,
                      np.zeros((5, t.size))])


def _with_cost(rhs, running_cost):
    def augmented(t, w):
        return np.vstack([rhs(t, w[:10]), running_cost(w[:10])])

    return augmented


def _ends(za, zb):
    # Rest at the origin to rest at (1, 1, 0); the cost state starts at 0.
    return np.concatenate([za[:5] - OBSTACLE_START, zb[:5] - OBSTACLE_END, za[10:]])


def _solve(rhs, running_cost, t, z, tol):
    cost = scipy.integrate.cumulative_trapezoid(running_cost(z), t, initial=0.0)
    sol = scipy.integrate.solve_bvp(_with_cost(rhs, running_cost), _ends, t,
                                    np.vstack([z, cost]), tol=tol,
                                    max_nodes=MAX_NODES)
    if sol.status != 0:
        raise RuntimeError(f"scipy solve_bvp failed: {sol.message}")
    return sol


@ft.cache
def obstacle(tol=TOL):
    """The obstacle problem (m = J = 1, b = 0.1, centre (0.5, 0.5)) along the README's
    continuation. Returns `{kappa: (cost, initial costates)}`."""
    t = np.linspace(0.0, 1.0, NODES)
    out, z = {}, lower_right_guess(t)
    for kappa in CONTINUATION:
        sol = _solve(obstacle_rhs(kappa=kappa),
                     ft.partial(obstacle_running_cost, kappa=kappa), t, z, tol)
        out[kappa] = float(sol.y[10, -1]), sol.y[5:10, 0].copy()
        z = sol.sol(t)[:10]
    return out


def _sleigh_cost(z, m=1.0, J=1.0, b=0.1):
    return ((m * z[9]) ** 2 + (J * z[8] / b) ** 2) / 2


@ft.cache
def sleigh(tol=TOL):
    """The sleigh without obstacle (m = J = 1, b = 0.1) from the diagonal path.
    Returns `(cost, initial costates)`."""
    t = np.linspace(0.0, 1.0, NODES)
    sol = _solve(lambda t, z: sleigh_rhs(z), _sleigh_cost, t, diagonal_guess(t), tol)
    return float(sol.y[10, -1]), sol.y[5:10, 0].copy()


if __name__ == "__main__":
    # The values, and their change from tol = 1e-8 to 1e-9 (the error estimate the
    # module docstring quotes).
    fine_obstacle, fine_sleigh = obstacle(1e-9), sleigh(1e-9)
    rows = [(f"obstacle kappa={k}", *obstacle()[k], *fine_obstacle[k])
            for k in CONTINUATION]
    rows.append(("sleigh", *sleigh(), *fine_sleigh))
    for name, cost, p, fine_cost, fine_p in rows:
        print(f"{name:22s} cost {cost!r:20s} d_cost/cost "
              f"{abs(cost - fine_cost) / cost:.1e}  d_p/|p| "
              f"{np.max(np.abs(p - fine_p)) / np.max(np.abs(p)):.1e}  p0 {p}")
