"""The result codes of every tdstar entry point.

`RESULTS` extends diffrax's enumeration (which itself extends optimistix's and
lineax's), so that a result coming back from an inner `diffrax.diffeqsolve` or
`optimistix.root_find` can be promoted into it without translation
(`RESULTS.promote(inner.result)`), and every message a user may see says what
happened and what to try.
"""

import diffrax as dfx


class RESULTS(dfx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    successful = ""
    stage_solve_failed = (
        "The implicit stage equations of a symplectic integrator did not converge to "
        "round-off within the allowed iterations. The step is too large for the "
        "local stiffness of the Hamiltonian vector field: try more `steps`, or an "
        "adaptive integrator such as `tdstar.Adaptive(diffrax.Dopri8())`."
    )
    nonfinite_state = (
        "The state became non-finite (inf or nan) during the integration. The "
        "Hamiltonian is probably singular on the path (for example a trajectory "
        "through the centre of the obstacle's navigation function) or the integration "
        "blew up. Try another initial state or guess, more steps, or a tighter "
        "tolerance."
    )
    shooting_max_steps = (
        "The shooting root finder reached `max_steps` without matching the boundary "
        "conditions. Try more `segments`, a better `guess` (a path or a previous "
        "Solution), a globalised root finder (`optimistix.LevenbergMarquardt` or "
        "`optimistix.Dogleg`), or continuation from an easier problem "
        "(`tdstar.sweep`)."
    )
    shooting_diverged = (
        "The shooting Newton iteration diverged. The guess is too far from a solution: "
        "try more `segments`, a better `guess`, `optimistix.LevenbergMarquardt`, or "
        "continuation from an easier problem (`tdstar.sweep`)."
    )
    continuation_step_rejected = (
        "A continuation step was rejected: even with a Jacobian fresh from the "
        "previous iterate, the Newton iteration from the predictor contracted too "
        "slowly (Deuflhard's monotonicity test), so the step towards this value was "
        "halved until `Continuation(max_halvings=...)` was spent. The solutions change "
        "fast here, or a fold (turning point) is near: give a finer sequence of "
        "values, raise `max_halvings`, try another `predictor`, or raise "
        "`ContinuationNewton(max_contraction=...)`."
    )
