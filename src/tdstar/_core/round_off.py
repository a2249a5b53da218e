"""Trust-region root finders stopped at the round-off floor of the residual.

optimistix's Gauss-Newton family (`optimistix.Dogleg`, `LevenbergMarquardt`) tests
convergence only on an accepted step (its Cauchy test on the step in `y` and in the
residual). Once the residual is at round-off, the ratio of actual to predicted
reduction that decides acceptance is noise: half the steps are rejected, and each
rejection quarters the trust region until a step small enough to pass the test
happens to be accepted (BENCHMARKS.md, bench_free_time, has the iterations this
cost). `stop_at_round_off` wraps such a solver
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
        # is nonzero after a rejected step. These are fields of optimistix's own
        # `_GaussNewtonState`, read as they are: were a later version to rename
        # them, every trust-region solve fails to trace here (and
        # tests/test_shooting.py says which field), rather than losing the stop.
        rejected = state.num_steps_since_acceptance
        residual = state.f_info.residual
        floor = (rejected > 0) & (self.solver.norm(residual) < self.solver.atol)
        return done | floor, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.solver.postprocess(fn, y, aux, args, options, state, tags,
                                       result)


def stop_at_round_off(root_finder: Any) -> Any:
    """`root_finder` wrapped by `_StopAtRoundOff` if it is of optimistix's
    Gauss-Newton family (whose `atol` and `norm` the test reads: abstract fields of
    that family); any other root finder (Newton, `tdstar.ContinuationNewton`, a
    user's own) unchanged."""
    if isinstance(root_finder, optx.AbstractGaussNewton):
        return _StopAtRoundOff(root_finder)
    return root_finder
