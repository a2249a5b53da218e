"""Independent references for tests/test_constraints.py: the sleigh about a hard disc
by CasADi + IPOPT (direct collocation, the constraint as a hard inequality).

Not tdstar: the dynamics are written out here (the sleigh of `tdstar.chaplygin_sleigh
_problem()` at m = J = 1, b = 0.1: x' = cos(th) v, y' = sin(th) v, th' = w, w' = 10 u1,
v' = u2, cost (u1^2 + u2^2) / 2; the force controls' ydot = (G^D)^{-1} u with
G^D = diag(b / J, 1 / m)), Legendre-Gauss collocation of degree 3 (order 6 on smooth
arcs), `g >= 0` at every node and collocation point, IPOPT to 1e-12.

Two transcriptions:

- `single`: one uniform mesh of N intervals (the constraint at its points only; the
  path may graze the disc between them). Converges at low order where the touch
  point falls inside an interval.
- `two_phase`: the horizon cut at a free time `tau` into two uniform meshes, with
  `g(x(tau)) = 0`: the touch point is a mesh node, each phase smooth, and the cost
  converges at the collocation's order (the table below). `g >= 0` is imposed on every
  other point of both phases too, and every other inequality is checked inactive.

Run: `python tests/constraint_reference.py` (needs casadi; prints the table quoted in
tests/test_constraints.py).
"""

import numpy as np


CENTRE, RADIUS = (0.56, 0.44), 0.1


def _f(ca, x, u):
    return ca.vertcat(ca.cos(x[2]) * x[4], ca.sin(x[2]) * x[4], x[3], 10 * u[0], u[1])


def _g(x):
    return (x[0] - CENTRE[0]) ** 2 + (x[1] - CENTRE[1]) ** 2 - RADIUS**2


def solve(N, phases=1, init=None, d=3, hard=True):
    """Cost, touch time (two phases) and the minimum of g over all points."""
    import casadi as ca

    tau = ca.collocation_points(d, "legendre")
    C, D, B = ca.collocation_coeff(tau)
    opti = ca.Opti()
    T_split = opti.variable() if phases == 2 else None
    bounds = [0.0, T_split, 1.0] if phases == 2 else [0.0, 1.0]
    cost, gs = 0, []
    X_prev = None
    for p in range(phases):
        a, b = bounds[p], bounds[p + 1]
        h = (b - a) / N
        X = opti.variable(5, N + 1)
        if X_prev is not None:
            opti.subject_to(X[:, 0] == X_prev)
            opti.subject_to(_g(X[:, 0]) == 0)
        for k in range(N):
            Xc = opti.variable(5, d)
            U = opti.variable(2, d)
            Z = ca.horzcat(X[:, k], Xc)
            Pidot = Z @ C
            for j in range(d):
                opti.subject_to(Pidot[:, j] == h * _f(ca, Xc[:, j], U[:, j]))
                cost += 0.5 * B[j] * h * ca.sumsqr(U[:, j])
                if hard:
                    gs.append(_g(Xc[:, j]))
            opti.subject_to(X[:, k + 1] == Z @ D)
            if hard and 0 < k:
                gs.append(_g(X[:, k]))
            if init is not None:
                # At the guessed touch time 0.49 for the second phase's mesh.
                a0, h0 = (a, h) if phases == 1 or p == 0 else (0.49, 0.51 / N)
                if phases == 2 and p == 0:
                    a0, h0 = 0.0, 0.49 / N
                opti.set_initial(Xc, init(a0 + h0 * (k + np.asarray(tau))))
                opti.set_initial(X[:, k], init(np.array([a0 + h0 * k]))[:, 0])
        X_prev = X[:, N]
        if p == 0:
            X_first = X
        X_last = X
    for gi in gs:
        opti.subject_to(gi >= 0)
    opti.subject_to(X_first[:, 0] == ca.DM([0, 0, 0, 0, 0]))
    opti.subject_to(X_last[:, N] == ca.DM([1, 1, 0, 0, 0]))
    if phases == 2:
        opti.subject_to(opti.bounded(0.2, T_split, 0.8))
        opti.set_initial(T_split, 0.49)
        # Start from the path below the disc's centre line (as tdstar's seed goes).
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": 0},
                {"print_level": 0, "tol": 1e-13, "constr_viol_tol": 1e-13,
                 "max_iter": 3000})
    sol = opti.solve()
    g_all = np.array([float(sol.value(gi)) for gi in gs]) if gs else np.zeros(1)
    t_split = float(sol.value(T_split)) if phases == 2 else float("nan")
    return float(sol.value(cost)), t_split, float(g_all.min())


def unconstrained_path(N=100):
    """The unconstrained optimum (which crosses the disc) as a function of time: the
    initial point of both transcriptions, so that IPOPT stays on the branch that
    passes the disc on its upper left side (other local optima go around the other
    way, with costs near 16.78)."""
    import casadi as ca

    tau = ca.collocation_points(3, "legendre")
    del tau
    J, X = _solve_unconstrained(N)
    ts = np.linspace(0.0, 1.0, N + 1)
    return lambda t: np.stack([np.interp(t, ts, X[i]) for i in range(5)])


def _solve_unconstrained(N):
    import casadi as ca

    d = 3
    tau = ca.collocation_points(d, "legendre")
    C, D, B = ca.collocation_coeff(tau)
    opti, h = ca.Opti(), 1.0 / N
    X = opti.variable(5, N + 1)
    cost = 0
    for k in range(N):
        Xc, U = opti.variable(5, d), opti.variable(2, d)
        Z = ca.horzcat(X[:, k], Xc)
        Pidot = Z @ C
        for j in range(d):
            opti.subject_to(Pidot[:, j] == h * _f(ca, Xc[:, j], U[:, j]))
            cost += 0.5 * B[j] * h * ca.sumsqr(U[:, j])
        opti.subject_to(X[:, k + 1] == Z @ D)
    opti.subject_to(X[:, 0] == ca.DM([0, 0, 0, 0, 0]))
    opti.subject_to(X[:, N] == ca.DM([1, 1, 0, 0, 0]))
    ts = np.linspace(0, 1, N + 1)
    opti.set_initial(X[0, :], ts)
    opti.set_initial(X[1, :], ts)
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": 0}, {"print_level": 0, "tol": 1e-12})
    sol = opti.solve()
    return float(sol.value(cost)), np.asarray(sol.value(X))


def main():
    import casadi  # noqa: F401  (fail early without it)

    init = unconstrained_path()
    for N in (25, 50, 100, 200):
        J, tau, gmin = solve(N, phases=2, init=init)
        print(f"two_phase N={N:4d} per phase: cost {J!r} touch {tau!r} "
              f"min g {gmin:.2e}")
    for N in (200, 400, 800):
        J, _, gmin = solve(N, phases=1, init=init)
        print(f"single    N={N:4d}: cost {J!r} min g {gmin:.2e}")


if __name__ == "__main__":
    main()


def solve_bounded(N, u1_max, d=3):
    """The sleigh (no disc) with the torque bound |u1| <= u1_max, by the same
    collocation (the bound at every collocation point, where the controls live):
    the reference of `tdstar.direct` with `bounds`."""
    import casadi as ca

    tau = ca.collocation_points(d, "legendre")
    C, D, B = ca.collocation_coeff(tau)
    opti, h = ca.Opti(), 1.0 / N
    X = opti.variable(5, N + 1)
    cost, u1s = 0, []
    for k in range(N):
        Xc, U = opti.variable(5, d), opti.variable(2, d)
        Z = ca.horzcat(X[:, k], Xc)
        Pidot = Z @ C
        for j in range(d):
            opti.subject_to(Pidot[:, j] == h * _f(ca, Xc[:, j], U[:, j]))
            cost += 0.5 * B[j] * h * ca.sumsqr(U[:, j])
            opti.subject_to(opti.bounded(-u1_max, U[0, j], u1_max))
            u1s.append(U[0, j])
        opti.subject_to(X[:, k + 1] == Z @ D)
    opti.subject_to(X[:, 0] == ca.DM([0, 0, 0, 0, 0]))
    opti.subject_to(X[:, N] == ca.DM([1, 1, 0, 0, 0]))
    ts = np.linspace(0, 1, N + 1)
    opti.set_initial(X[0, :], ts)
    opti.set_initial(X[1, :], ts)
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": 0},
                {"print_level": 0, "tol": 1e-12, "max_iter": 3000})
    sol = opti.solve()
    return float(sol.value(cost)), float(np.max(np.abs([sol.value(u) for u in u1s])))
