"""Progress meters for `tdstar.sweep`, in the manner of diffrax's.

A sweep reports progress between its compiled chunks, on the host: the meter is
told how many points each chunk solved and how many of them failed. (diffrax's
meters report from inside the compiled loop through callbacks; a sweep's unit of
work is a whole solve, and its chunks are already separate calls, so the host is
the simpler place.) A meter other than `NoProgressMeter` splits the sweep into
chunks of about 2% of its points unless `chunk_size` is given.
"""

import abc
import math
import sys
import time
from typing import Any

import equinox as eqx


class AbstractProgressMeter(eqx.Module):
    """Base class for the progress meters of `tdstar.sweep`.

    Subclasses implement `init`, `update` and `close`; they are called on the host
    between compiled chunks, never inside `jax.jit`.
    """

    @abc.abstractmethod
    def init(self, total: int, desc: str) -> Any:
        """Start a meter for `total` points; returns its state."""

    @abc.abstractmethod
    def update(self, state: Any, done: int, failed: int) -> Any:
        """`done` more points solved, `failed` of them not converged; the new state."""

    @abc.abstractmethod
    def close(self, state: Any) -> None:
        """The sweep has ended."""

    def chunk_size(self, total: int) -> int:
        """The default number of points per compiled chunk for a sweep of `total`."""
        return max(1, math.ceil(total / 50))


class NoProgressMeter(AbstractProgressMeter):
    """Report nothing (the default): the sweep runs as one compiled call."""

    def init(self, total, desc):
        return None

    def update(self, state, done, failed):
        return None

    def close(self, state):
        pass

    def chunk_size(self, total):
        return total


class _TextState(eqx.Module):
    total: int
    desc: str
    start: float
    done: int = 0
    failed: int = 0


class TextProgressMeter(AbstractProgressMeter):
    """One line on stderr, rewritten after every chunk: points solved, failed, time."""

    def init(self, total, desc):
        return _TextState(total=total, desc=desc, start=time.perf_counter())

    def update(self, state, done, failed):
        state = _TextState(total=state.total, desc=state.desc, start=state.start,
                           done=state.done + done, failed=state.failed + failed)
        seconds = time.perf_counter() - state.start
        sys.stderr.write(
            f"\r{state.desc}: {state.done}/{state.total} points, {state.failed} "
            f"failed, {seconds:.1f} s"
        )
        sys.stderr.flush()
        return state

    def close(self, state):
        sys.stderr.write("\n")
        sys.stderr.flush()


class TqdmProgressMeter(AbstractProgressMeter):
    """A tqdm progress bar with the count of failed points (needs `tqdm` installed).

    **Raises:** `ValueError` when the sweep starts if `tqdm` cannot be imported.
    """

    def init(self, total, desc):
        try:
            from tqdm.auto import tqdm
        except ImportError as e:
            raise ValueError(
                "`progress_meter=tdstar.TqdmProgressMeter()` needs tqdm (`pip install "
                "tqdm`); `tdstar.TextProgressMeter()` needs nothing."
            ) from e
        return [tqdm(total=total, desc=desc, unit="pt"), 0]

    def update(self, state, done, failed):
        bar, total_failed = state
        bar.update(done)
        bar.set_postfix(failed=total_failed + failed)
        return [bar, total_failed + failed]

    def close(self, state):
        state[0].close()
