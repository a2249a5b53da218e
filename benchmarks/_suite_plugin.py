"""A pytest plugin for `bench_suite.py`: JAX's compile events in this process, written
to `$TDSTAR_SUITE_REPORT_DIR/<pid>.json` when the process's session ends."""

import json
import os


_TOTALS = {"programs": 0, "compile": 0.0, "trace": 0.0, "lower": 0.0,
           "big_programs": 0, "big_compile": 0.0, "loaded": 0}


def _duration(event, seconds, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
        _TOTALS["programs"] += 1
        _TOTALS["compile"] += seconds
        if seconds > 1.0:
            _TOTALS["big_programs"] += 1
            _TOTALS["big_compile"] += seconds
    elif event == "/jax/core/compile/jaxpr_trace_duration":
        _TOTALS["trace"] += seconds
    elif event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
        _TOTALS["lower"] += seconds


def _span(event, start, end, **kwargs):
    if event == "/tdstar/cache/load":
        _TOTALS["loaded"] += 1


def pytest_configure(config):
    import jax

    jax.monitoring.register_event_duration_secs_listener(_duration)
    jax.monitoring.register_event_time_span_listener(_span)


def pytest_unconfigure(config):
    folder = os.environ.get("TDSTAR_SUITE_REPORT_DIR")
    if folder:
        with open(os.path.join(folder, f"{os.getpid()}.json"), "w") as f:
            json.dump(_TOTALS, f)
