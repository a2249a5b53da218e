"""Independent references for tests/test_boundary_arcs.py: the sleigh with a speed
limit `v <= vmax` (and the hard disc of tests/test_constraints.py) by CasADi + IPOPT.

Not tdstar: the dynamics written out as in tests/constraint_reference.py (the sleigh at
m = J = 1, b = 0.1: x' = cos(th) v, y' = sin(th) v, th' = w, w' = 10 u1, v' = u2, cost
(u1^2 + u2^2) / 2), Legendre-Gauss collocation of degree 3, IPOPT to 1e-13.

Two transcriptions:

- `single`: one uniform mesh of N intervals, `v <= vmax` (and `g >= 0` for the disc) as
  hard inequalities at every node and collocation point: no structure assumed.
- `phases`: the horizon cut at free times into uniform meshes, one phase per arc of
  the structure that `single` shows (entry, touch, exit: `[0, t_in]`, `[t_in, tau]`,
  `[tau, t_out]`, `[t_out, 1]`), `v = vmax` on the boundary phases, `g(tau) = 0` at the
  disc's touch, and the inequalities on every other point: each phase smooth, so the
  cost converges at the collocation's order.

Run: `python tests/boundary_arc_reference.py` (needs casadi; prints the values quoted
in tests/test_boundary_arcs.py).
"""

import numpy as np


CENTRE, RADIUS = (0.56, 0.44), 0.1


def _f(ca, x, u):
    return ca.vertcat(ca.cos(x[2]) * x[4], ca.sin(x[2]) * x[4], x[3], 10 * u[0], u[1])


def _disc(x):
    return (x[0] - CENTRE[0]) ** 2 + (x[1] - CENTRE[1]) ** 2 - RADIUS**2


def solve(N, vmax, disc=True, cuts=None, d=3):
    """`(cost, cut times, min of the inequalities)`. `cuts=None`: one mesh;
    otherwise the guessed times of the structure, `(t_in, tau, t_out)` with the disc
    or `(t_in, t_out)` without: a phase per arc, `v = vmax` on the boundary phases."""
    import casadi as ca

    tau = ca.collocation_points(d, "legendre")
    C, D, B = ca.collocation_coeff(tau)
    opti = ca.Opti()
    if cuts is None:
        ends, boundary, touch = [0.0, 1.0], [False], None
    else:
        T = [opti.variable() for _ in cuts]
        for t, guess in zip(T, cuts):
            opti.set_initial(t, guess)
        ends = [0.0, *T, 1.0]
        boundary = [False, True, True, False] if disc else [False, True, False]
        touch = 2 if disc else None  # the node between phases 1 and 2
        for a, b in zip(ends[:-1], ends[1:]):
            opti.subject_to(b - a >= 0.02)
    cost, ineq, X_prev, first = 0, [], None, None
    for p in range(len(ends) - 1):
        a, b = ends[p], ends[p + 1]
        h = (b - a) / N
        X = opti.variable(5, N + 1)
        # The unconstrained optimum's speed profile as a first guess, clipped.
        s = np.linspace(0, 1, N + 1)
        if cuts is None:
            opti.set_initial(X[4, :], np.minimum(vmax, 6 * s * (1 - s) * 1.5))
        if X_prev is not None:
            opti.subject_to(X[:, 0] == X_prev)
            if touch is not None and p == touch:
                opti.subject_to(_disc(X[:, 0]) == 0)
        else:
            first = X
        for k in range(N):
            Xc = opti.variable(5, d)
            U = opti.variable(2, d)
            Z = ca.horzcat(X[:, k], Xc)
            Pidot = Z @ C
            for j in range(d):
                opti.subject_to(Pidot[:, j] == h * _f(ca, Xc[:, j], U[:, j]))
                cost += 0.5 * B[j] * h * ca.sumsqr(U[:, j])
                points = [Xc[:, j]] + ([X[:, k]] if k > 0 else [])
                for x in points:
                    if boundary[p]:
                        opti.subject_to(x[4] == vmax)
                    else:
                        ineq.append(vmax - x[4])
                    if disc:
                        ineq.append(_disc(x))
            opti.subject_to(X[:, k + 1] == Z @ D)
            if boundary[p]:
                opti.subject_to(X[4, k + 1] == vmax)
        X_prev = X[:, N]
    for gi in ineq:
        opti.subject_to(gi >= 0)
    opti.subject_to(first[:, 0] == ca.DM([0, 0, 0, 0, 0]))
    opti.subject_to(X_prev == ca.DM([1, 1, 0, 0, 0]))
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": 0},
                {"print_level": 0, "tol": 1e-13, "constr_viol_tol": 1e-13,
                 "max_iter": 3000})
    sol = opti.solve()
    g_min = min(float(sol.value(gi)) for gi in ineq)
    times = [float(sol.value(t)) for t in ends[1:-1]]
    return float(sol.value(cost)), times, g_min


def main():
    for disc in (False, True):
        print(f"vmax = 2, disc = {disc}")
        for N in (200, 400):
            print("  single", N, solve(N, 2.0, disc))
        cuts = (0.38, 0.48, 0.62) if disc else (0.38, 0.62)
        for N in (50, 100, 200):
            print("  phases", N, solve(N, 2.0, disc, cuts))


if __name__ == "__main__":
    main()
