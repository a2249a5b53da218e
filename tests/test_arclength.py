"""Pseudo-arclength continuation (`tdstar.Arclength`) through a fold and a branch point.

The problems are two-point problems for `q'' + lam f(q) = 0, q(0) = q(1) = 0`, written
as tdstar BVPs: with `H = pq y - py lam f(q)` the state equations `q' = y`,
`y' = -lam f(q)` do not involve the costates, and the conditions `q(0) = 0`,
`py(0) = 0` (`Fixed` with `y` free), `pq(0) = 0`, `q(1) = 0` (`bc`) make the costates
vanish identically, so that the solutions are exactly those of the second-order
problem (and the costate block of the shooting Jacobian stays regular on the way).

- `f(q) = e^q` (Gelfand-Bratu): `q = -2 ln(cosh((x - 1/2) th/2) / cosh(th/4))` with
  `th = sqrt(2 lam) cosh(th/4)`, i.e. `lam(th) = th^2 / (2 cosh^2(th/4))`; two
  solutions for `lam < lam*`, the fold where `dlam/dth = 0`, i.e.
  `(th/4) tanh(th/4) = 1`, `lam* = 3.513830719125162` (e.g. Boyd, "An analytical and
  numerical study of the two-dimensional Bratu equation", J. Sci. Comput. 1986).
- `f(q) = sin q`: the trivial branch `q = 0` for every `lam`, with simple branch
  points (pitchforks) where the linearisation `w'' + lam w = 0, w(0) = w(1) = 0` has a
  solution: `lam = (k pi)^2`.

One Hamiltonian with `f = (1 - c) e^q + c sin q` (`c` in `args`) serves both, and
one `Arclength.max_steps`, so that every arclength call below reuses one compiled
program. The expected values are computed here from these closed forms with scipy's
`brentq`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import brentq

import tdstar


POINTS = 40  # Arclength.max_steps everywhere (one compiled program)
LAM_STAR_LITERATURE = 3.513830719125162


def _H(q, y, pq, py, args):
    lam, c = args["lam"], args["c"]
    f = (1 - c) * jnp.exp(q[0]) + c * jnp.sin(q[0])
    # `wall`: the flows turn non-finite beyond it (for the per-point status test).
    blow_up = jnp.where(lam > args["wall"], jnp.nan, 0.0)
    return pq[0] * y[0] - py[0] * lam * f * (1 + blow_up)


def _theta(lam, upper):
    g = lambda th: th - np.sqrt(2 * lam) * np.cosh(th / 4)  # noqa: E731
    th_star = _theta_star()
    return brentq(g, th_star, 40.0, xtol=1e-15) if upper else brentq(
        g, 1e-9, th_star, xtol=1e-15)


def _theta_star():
    return brentq(lambda th: th / 4 * np.tanh(th / 4) - 1, 1.0, 10.0, xtol=1e-15)


def _lam_of_theta(th):
    return th**2 / (2 * np.cosh(th / 4) ** 2)


def _slope(th):  # q'(0) of the closed-form solution
    return th * np.tanh(th / 4)


def _peak(th):  # q(1/2) = max q
    return 2 * np.log(np.cosh(th / 4))


@pytest.fixture(scope="module")
def bvp():
    ham = tdstar.Hamiltonian(_H, 1, 1)
    return tdstar.BVP(ham, 0.0, 1.0, tdstar.Fixed(q=[0.0], y=[0.0], free_y=[0]), None,
                      bc=lambda z0, z1, args: jnp.stack([z0[2], z1[0]]))


def _rest(t):
    return jnp.zeros(1), jnp.zeros(1)


def _args(lam, c=0.0, wall=np.inf):
    return {"lam": lam, "c": c, "wall": wall}


@pytest.fixture(scope="module")
def bratu(bvp):
    """From lam = 1 on the lower branch (Newton from rest finds it), around the fold,
    back to lam = 1 on the upper branch (`p_min = 1`)."""
    mode = tdstar.Arclength("lam", 0.1, POINTS, ds_max=0.4, p_min=1.0)
    return tdstar.sweep(bvp, _args(1.0), guess=_rest, mode=mode)


def point(sol, i):
    # (The Hamiltonian's function is not batched; its arrays are.)
    return jax.tree.map(lambda x: x[i] if eqx.is_array(x) else x, sol)


def test_closed_form_fold():
    # The closed form's fold against the literature value (checks the reference).
    assert abs(_lam_of_theta(_theta_star()) - LAM_STAR_LITERATURE) < 1e-13


def test_fold_located(bratu):
    lam_star = _lam_of_theta(_theta_star())
    assert bratu.fold_parameter.shape == (1,)
    assert bool(bratu.fold_located[0])
    # Measured 1.7e-12 (the fold of the 8 x 8-step GL3 shooting map; the location
    # itself is to round-off).
    assert abs(float(bratu.fold_parameter[0]) - lam_star) < 1e-8
    # It lies between the two points where the tangent's parameter component
    # changes sign, and the branch turns there only.
    i = int(bratu.fold_index[0])
    dlam = np.asarray(bratu.tangent[:, -1])
    assert dlam[i] > 0 > dlam[i + 1]
    assert np.sum(np.diff(np.sign(dlam)) != 0) == 1
    s = np.asarray(bratu.arclength)
    assert s[i] < float(bratu.fold_arclength[0]) < s[i + 1]
    # The solution at the fold is the closed form's at th* (q'(0) = th* tanh(th*/4)).
    fold = bratu.folds
    assert abs(float(fold.zs[0, 0, 1]) - _slope(_theta_star())) < 1e-7
    assert bool(fold.converged[0])
    # No branch point on the Bratu branch.
    assert bratu.branch_point_parameter.shape == (0,)


def test_passes_fold_and_returns_on_upper_branch(bratu):
    lam = np.asarray(bratu.parameter)
    n = int(bratu.size)
    assert lam.shape == (n,) and n < POINTS
    assert lam[0] == 1.0 and lam.max() > 3.0
    # The last point is placed on the end of the range, to round-off.
    assert abs(lam[-1] - 1.0) < 1e-12
    first, last = point(bratu.solution, 0), point(bratu.solution, n - 1)
    th_low, th_up = _theta(1.0, False), _theta(1.0, True)
    # q'(0) and max q against the closed form's two solutions at lam = 1: the
    # integrator's error (GL3, 8 x 8 steps; measured 2.6e-10 on the upper branch,
    # where q'(0) = 10.85; max q to 3.9e-11).
    assert abs(float(first.zs[0, 1]) - _slope(th_low)) < 1e-9
    assert abs(float(last.zs[0, 1]) - _slope(th_up)) < 1e-8
    # max q = q(1/2), the middle node of the 8 segments.
    assert float(last.ts[4]) == 0.5
    assert abs(float(last.zs[4, 0]) - _peak(th_up)) < 1e-8
    # Every point on the way solves the problem at its own parameter value: the
    # points are on the closed form's branch (lam from q'(0) by the closed form).
    for i in range(n):
        y0 = float(bratu.solution.zs[i, 0, 1])
        th = brentq(lambda t, y0=y0: _slope(t) - y0, 1e-9, 40.0, xtol=1e-15)
        assert abs(_lam_of_theta(th) - lam[i]) < 1e-8


def test_per_point_status_and_tangents(bratu):
    sol = bratu.solution
    assert sol.converged.shape == (int(bratu.size),)
    assert bool(np.all(sol.converged))
    assert np.all(np.asarray(sol.result._value) == 0)  # RESULTS.successful
    assert float(np.max(sol.residual)) < 1e-10
    # Each point's args carry its own parameter value.
    np.testing.assert_array_equal(np.asarray(sol.args["lam"]),
                                  np.asarray(bratu.parameter))
    # Unit tangents in the theta-norm (theta = 0.5), oriented along the branch:
    # successive ones make an acute angle, and the arclength grows by the steps.
    t = np.asarray(bratu.tangent)
    nu = t.shape[1] - 1
    w = np.concatenate([np.full(nu, 0.5 / nu), [0.5]])
    np.testing.assert_allclose(np.sum(w * t**2, axis=1), 1.0, rtol=1e-12)
    assert np.all(np.sum(w * t[1:] * t[:-1], axis=1) > 0)
    np.testing.assert_allclose(np.diff(np.asarray(bratu.arclength)),
                               np.asarray(bratu.step)[1:], rtol=1e-12)


def test_step_adaptation(bratu):
    steps = np.asarray(bratu.step)[1:-1]  # the last is shortened onto the bound
    # From ds = 0.1, grown by `grow` = 1.5 on fast steps up to ds_max = 0.4, never
    # above it; halved on failures: every ratio is 1.5, 1, a power of 1/2, or the
    # cap.
    np.testing.assert_allclose(steps[:4], [0.1, 0.15, 0.225, 0.3375], rtol=1e-12)
    assert steps.max() > 0.3 and np.all(steps <= 0.4 * (1 + 1e-12))
    for before, after in zip(steps[:-1], steps[1:]):
        ratio = after / before
        halvings = np.log2(1 / ratio) if ratio < 1 else 0.0
        assert (np.isclose(ratio, 1.5, rtol=1e-12) or np.isclose(ratio, 1.0, rtol=1e-12)
                or np.isclose(after, 0.4, rtol=1e-12)
                or np.isclose(halvings, round(halvings), rtol=0, atol=1e-9)), (
            before, after)


def test_branch_point_located(bvp):
    # The trivial branch of q'' + lam sin q = 0 through its first pitchfork.
    mode = tdstar.Arclength("lam", 0.5, POINTS, ds_max=2.0, p_max=15.0)
    branch = tdstar.sweep(bvp, _args(5.0, c=1.0), guess=_rest, mode=mode)
    assert bool(np.all(branch.solution.converged))
    assert branch.branch_point_parameter.shape == (1,)
    assert bool(branch.branch_point_located[0])
    # Measured 2.7e-12 from pi^2 (the integrator's error on w'' + pi^2 w = 0).
    assert abs(float(branch.branch_point_parameter[0]) - np.pi**2) < 1e-8
    sign = np.asarray(branch.determinant_sign)
    i = int(branch.branch_point_index[0])
    assert sign[i] == -sign[i + 1] and np.sum(np.diff(sign) != 0) == 1
    assert branch.fold_parameter.shape == (0,)
    # On the trivial branch the unknowns stay zero and the tangent is the
    # parameter's direction; the branch ends on p_max.
    assert float(np.max(np.abs(branch.solution.zs))) == 0.0
    np.testing.assert_allclose(np.asarray(branch.tangent[:, -1]), np.sqrt(2.0),
                               rtol=1e-12)
    assert abs(float(branch.parameter[-1]) - 15.0) < 1e-12


def test_natural_parameter_continuation_stops_at_fold(bvp):
    # The existing Continuation mode over lam in [1, 4]: every value below the fold
    # is solved, none beyond it (there is no solution there), and it cannot come
    # back on the upper branch: the arclength mode is needed for that.
    lams = np.linspace(1.0, 4.0, 16)
    sols = tdstar.sweep(bvp, {"lam": lams, "c": 0.0, "wall": np.inf},
                        in_axes={"lam": 0, "c": None, "wall": None}, guess=_rest)
    converged = np.asarray(sols.converged)
    lam_star = _lam_of_theta(_theta_star())
    np.testing.assert_array_equal(converged, lams < lam_star)
    assert np.all(np.asarray(sols.result._value)[~converged] != 0)


def test_failed_step_ends_branch_with_status(bvp):
    # Beyond `wall` the flows are NaN: the steps into it fail and are halved until
    # below ds_min; the branch ends there with a failed last point and its cause.
    mode = tdstar.Arclength("lam", 0.1, POINTS, ds_max=0.4)
    branch = tdstar.sweep(bvp, _args(1.0, wall=2.0), guess=_rest, mode=mode)
    n = int(branch.size)
    conv = np.asarray(branch.solution.converged)
    assert conv.shape == (n,) and np.all(conv[:-1]) and not conv[-1]
    assert point(branch.solution, n - 1).result == tdstar.RESULTS.nonfinite_state
    lam = np.asarray(branch.parameter)
    assert np.all(lam[:-1] <= 2.0)
    # The last converged point is within ds_min = ds / 1024 (in the theta-norm; the
    # parameter moves by at most ds_min / sqrt(1 - theta) per unit step) of it.
    assert 2.0 - lam[-2] < 2 * 0.1 / 1024 * np.sqrt(2.0)
    with pytest.raises(tdstar.ShootingError, match="points failed"):
        tdstar.sweep(bvp, _args(1.0, wall=2.0), guess=_rest, mode=mode, throw=True)


def test_bad_input(bvp):
    mode = tdstar.Arclength("kappa", 0.1, POINTS)
    with pytest.raises(ValueError, match="'kappa'"):
        tdstar.sweep(bvp, _args(1.0), guess=_rest, mode=mode)
    nested = tdstar.Arclength(("p", "lam"), 0.1, POINTS)
    with pytest.raises(ValueError, match=r"`args\['p'\]` has no 'lam'"):
        tdstar.sweep(bvp, {"p": {"mu": 1.0}}, guess=_rest, mode=nested)
    with pytest.raises(ValueError, match="args` is None"):
        tdstar.sweep(bvp, None, guess=_rest, mode=mode)
    for ds in (0.0, -0.1, np.nan):
        with pytest.raises(ValueError, match="`ds`"):
            tdstar.Arclength("lam", ds, POINTS)
    with pytest.raises(ValueError, match="must be a scalar"):
        tdstar.sweep(bvp, _args(jnp.ones(3)), guess=_rest,
                     mode=tdstar.Arclength("lam", 0.1, POINTS))
    with pytest.raises(ValueError, match="`direction`"):
        tdstar.Arclength("lam", 0.1, POINTS, direction=0)
    with pytest.raises(ValueError, match="`ds_min`"):
        tdstar.Arclength("lam", 0.1, POINTS, ds_min=0.2)
    with pytest.raises(ValueError, match="`p_min` < `p_max`"):
        tdstar.Arclength("lam", 0.1, POINTS, p_min=2.0, p_max=1.0)
    with pytest.raises(ValueError, match="`theta`"):
        tdstar.Arclength("lam", 0.1, POINTS, theta=1.0)
    with pytest.raises(ValueError, match="`max_steps`"):
        tdstar.Arclength("lam", 0.1, 0)
    with pytest.raises(ValueError, match="`parameter`"):
        tdstar.Arclength(["lam"], 0.1, POINTS)
    good = tdstar.Arclength("lam", 0.1, POINTS, p_min=2.0)
    with pytest.raises(ValueError, match="outside"):
        tdstar.sweep(bvp, _args(1.0), guess=_rest, mode=good)
    with pytest.raises(ValueError, match="`in_axes`"):
        tdstar.sweep(bvp, _args(1.0), guess=_rest, in_axes={"lam": 0},
                     mode=tdstar.Arclength("lam", 0.1, POINTS))
    with pytest.raises(ValueError, match="ContinuationNewton"):
        tdstar.sweep(bvp, _args(1.0), guess=_rest,
                     root_finder=optx.Newton(rtol=1e-8, atol=1e-8),
                     mode=tdstar.Arclength("lam", 0.1, POINTS))


@pytest.mark.parametrize("integrator", [tdstar.GaussLegendre(3), tdstar.RungeKutta()],
                         ids=["GL3", "DOP853"])
def test_bordered_jacobian_is_plain_autodiff(bvp, integrator):
    # The corrector's bordered Jacobian [R_u, R_lam] (the segments' blocks and their
    # parameter column from one forward pass; for the explicit, lockstep method 2n + 1
    # tangents pushed through all segments at once) against plain forward-mode
    # autodiff of the same residual through every flow: equal to round-off.
    from tdstar._shooting.shooting import Shooting
    from tdstar._sweeps.corrector import _Context, _residual
    from tdstar._sweeps.parameter import _as_path

    shooting = Shooting(bvp, integrator, 4, 4)
    args = {"lam": jnp.asarray(2.0), "c": jnp.asarray(0.3), "wall": jnp.asarray(9.0)}
    ctx = _Context(shooting=shooting, method=tdstar.ContinuationNewton(), args=args,
                   path=_as_path("lam"), weights=jnp.ones(1), max_steps=jnp.asarray(1))

    def plain(x):
        nodes = shooting.nodes(x[:-1])
        a = ctx.at(x[-1])
        ts = shooting.node_times(None)
        ends, _ = shooting.flows(nodes, ts[:-1], ts[1:], a)
        return shooting.assemble(nodes, ends, a)

    n_u = shooting.unknowns(jnp.zeros((4, 4))).shape[0]
    x = jnp.concatenate([0.3 * jnp.cos(jnp.arange(n_u)), jnp.array([2.2])])
    # (Jitted: op by op the two cases took 8.5 s, jitted 6.8 s.)
    np.testing.assert_allclose(np.asarray(jax.jit(plain)(x)),
                               np.asarray(eqx.filter_jit(_residual)(x, ctx)),
                               rtol=0, atol=1e-15)
    exact = np.asarray(eqx.filter_jit(lambda c, x_: c.jacobian(x_))(ctx, x))
    want = np.asarray(jax.jit(jax.jacfwd(plain))(x))
    assert exact.shape == (n_u, n_u + 1)
    np.testing.assert_allclose(exact, want, rtol=0, atol=1e-12)
    assert np.max(np.abs(exact[:, -1])) > 0.1  # the parameter column is not zero
