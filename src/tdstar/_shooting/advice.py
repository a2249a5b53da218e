"""What to try after a failed solve, for the problem at hand (issue 32).

The result's own message (`tdstar.RESULTS`) is fixed text; this adds the advice that
depends on the problem: built from mechanics (`tdstar.OptimalControlProblem`, which
`tdstar.direct` can seed) or a Hamiltonian by hand, with a free final time or not.
"""


def advice(bvp) -> str:
    """The problem-specific lines of `tdstar.ShootingError`'s "What to try" for the
    `tdstar.BVP` `bvp` (empty for `None`)."""
    if bvp is None:
        return ""
    lines = []
    if bvp.problem is not None:
        lines.append(
            "This BVP is built from an OptimalControlProblem: with no `guess`, "
            "`tdstar.solve` seeds itself with `tdstar.direct` (the discrete problem "
            "needs no costates); a callable guess `t -> (q, y)` should have "
            "velocities `y` consistent with the path (at rest, a nonholonomic "
            "system's shooting Jacobian is singular).")
    else:
        lines.append(
            "This BVP is given a Hamiltonian, not an OptimalControlProblem: the "
            "default guess is the straight line with zero costates, at rest. "
            "Give a path with its costates, "
            "`t -> (q, y, pq, py)`, or build the problem from its mechanics "
            "(`tdstar.OptimalControlProblem`), which `tdstar.direct` can seed.")
    if bvp.free_time:
        lines.append(
            "The final time is free: the solve starts from `FreeTime(guess)`'s "
            "horizon; try another, or solve on that fixed horizon first and pass "
            "the Solution as `guess` (it brings its horizon).")
    return "\n".join(lines) + "\n"
