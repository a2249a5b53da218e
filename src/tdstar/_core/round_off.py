"""Trust-region root finders stopped at the round-off floor of the residual.

optimistix's Gauss-Newton family (`optimistix.Dogleg`, `LevenbergMarquardt`) tests
convergence only on an accepted step (its Cauchy test on the step in `y` and in the
residual). Once the residual is at round-off, the ratio of actual to predicted
reduction that decides acceptance is noise: half the steps are rejected, and each
rejection quarters the trust region until a step small enough to pass the test
happens to be accepted. On the free-final-time sleigh from the bent path, Dogleg with
rtol = atol = 1e-10 reached a residual of 1e-14 at its 9th step and took 5 more,
rejected or round-off sized, before it stopped (14); the same solve with T fixed
stopped at 8 by luck, and with Gauss-Legendre took 12 where 8 reached round-off
(benchmarks/bench_free_time.py, 2026-12-22). `stop_at_round_off` wraps such a solver
so that a rejected step ends the solve when the residual at the accepted point is
already below the solver's `atol` (in its `norm`): there is nothing left for the
solver to reduce, and the point returned is that accepted one.
"""

from typing import Any

import optimistix as optx


class _StopAtRoundOff(optx.AbstractLeastSquaresSolver):
    """`solver` (an `optimistix.AbstractGaussNewton`), which also stops on a rejected
    step when the residual at its accepted point is below `solver.atol`."""

    solver: optx.AbstractGaussNewton

    @property
    def rtol(self):
        return self.solver.rtol

    @property
    def atol(self):
        return self.solver.atol

    @property
    def norm(self):  # pyright: ignore[reportIncompatibleMethodOverride]
        return self.solver.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return self.solver.init(fn, y, args, options, f_struct, aux_struct, tags)

    def step(self, fn, y, args, options, state, tags):
        return self.solver.step(fn, y, args, options, state, tags)

    def terminate(self, fn, y, args, options, state, tags):
        done, result = self.solver.terminate(fn, y, args, options, state, tags)
        # `f_info` is the accepted point's (the `y` the solver returns); the count
        # is nonzero after a rejected step. (Fields of optimistix's own state: were
        # a later version to rename them, the solver runs as it is.)
        rejected = getattr(state, "num_steps_since_acceptance", None)
        f_info = getattr(state, "f_info", None)
        if rejected is None or not hasattr(f_info, "residual"):
            return done, result
        floor = (rejected > 0) & (self.solver.norm(f_info.residual) < self.solver.atol)
        return done | floor, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.solver.postprocess(fn, y, aux, args, options, state, tags,
                                       result)


def stop_at_round_off(root_finder: Any) -> Any:
    """`root_finder` wrapped by `_StopAtRoundOff` if it is of optimistix's
    Gauss-Newton family with the `atol` and `norm` that the test reads; any other
    root finder (Newton, `tdstar.ContinuationNewton`, a user's own) unchanged."""
    if isinstance(root_finder, optx.AbstractGaussNewton) and all(
        hasattr(root_finder, name) for name in ("atol", "norm")
    ):
        return _StopAtRoundOff(root_finder)
    return root_finder
