"""What `import tdstar` does to the process: nothing the user's own JAX code would
notice (issue 31: "the user's own unrelated JAX code is not changed behind their
back").

Each test runs in a child process: this one has long started XLA's backend.
"""

import os
import subprocess
import sys


SRC = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")


def _run(code: str, env_extra=None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=SRC)
    env.pop("XLA_FLAGS", None)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)


def test_import_does_not_start_the_backend(tmp_path):
    # XLA reads XLA_FLAGS once, when its backend starts. A user who sets them after
    # `import tdstar` (a dump folder here, whose existence is the observable) must
    # still get them: before the fix a module-level `jnp.zeros` in
    # tdstar/_model/kinematic.py started the backend at import and the flags were
    # silently ignored.
    dump = tmp_path / "dump"
    code = (
        "import os\n"
        "import tdstar\n"
        f"os.environ['XLA_FLAGS'] = '--xla_dump_to={dump}'\n"
        "import jax.numpy as jnp\n"
        "jnp.zeros(3).block_until_ready()\n"
    )
    out = _run(code)
    assert out.returncode == 0, out.stderr
    assert dump.is_dir() and any(dump.iterdir()), (
        "XLA_FLAGS set after `import tdstar` were ignored: the import started XLA's "
        "backend")


def test_import_leaves_jax_config_alone():
    # tdstar refuses float32 at its entry points rather than switching JAX to
    # float64 itself; importing it changes no JAX setting.
    code = (
        "import jax\n"
        "before = {k: getattr(jax.config, k) for k in ('jax_enable_x64', "
        "'jax_numpy_rank_promotion', 'jax_default_matmul_precision', "
        "'jax_compilation_cache_dir')}\n"
        "import tdstar\n"
        "after = {k: getattr(jax.config, k) for k in before}\n"
        "assert before == after, (before, after)\n"
        "import sys\n"
        "assert 'scipy' not in sys.modules and 'matplotlib' not in sys.modules\n"
    )
    out = _run(code)
    assert out.returncode == 0, out.stderr
