"""The tests marked `user_xla` again, at the XLA flags users get.

The suite compiles with XLA's LLVM at -O0 and its older emitters (tests/conftest.py),
which compute the same IEEE operations but not necessarily in the same order or with
the same vectorised libm as XLA's defaults. The tests that claim bit-for-bit or tight
agreement are marked `user_xla`; this module runs them in a child pytest with the
XLA_FLAGS the suite was started with (TDSTAR_TEST_USER_XLA=1 tells conftest.py to add
nothing). Chosen to be cheap: about 12 s of CPU in the child on the 2-core machine
(start-up and collection 3 s, the lockstep integrator 5 s, the sleigh against scipy
3 s, `bound_whole`'s exact derivatives 1.5 s).
"""

import os
import pathlib
import re
import subprocess
import sys


TESTS = pathlib.Path(__file__).parent
MARK = "@pytest.mark.user_xla"


def test_marked_tests_pass_at_default_xla_flags():
    files = sorted(p for p in TESTS.glob("test_*.py")
                   if p.name != pathlib.Path(__file__).name and MARK in p.read_text())
    marks = sum(p.read_text().count(MARK) for p in files)
    assert marks >= 4, files
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("TDSTAR_TEST_XLA_FLAGS_BEFORE", "")
    env["TDSTAR_TEST_USER_XLA"] = "1"
    # conftest.py added its fast-compile flags to this process's, not the child's.
    assert env["XLA_FLAGS"] != os.environ["XLA_FLAGS"]
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist",
         "-p", "no:cacheprovider",
         "-o", "addopts=", "-m", "user_xla", *map(str, files)],
        cwd=TESTS.parent, env=env, capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-3000:]
    # Every marked test ran (a parametrised one counts once per case).
    passed = re.search(r"(\d+) passed", out.stdout)
    assert passed and int(passed.group(1)) >= marks, out.stdout[-3000:]
