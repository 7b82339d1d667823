"""The CI's hypothesis profile is derandomised: two runs of a property test under it try the
same examples (a failure in CI is the same failure on a laptop), where the everyday profile
draws new ones. Run in subprocesses with this suite's own conftest.py."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # four pytest processes

TESTS = Path(__file__).resolve().parent

PROPERTY = """
import os
from hypothesis import given, strategies as st

@given(st.floats(allow_nan=False))
def test_draws(x):
    with open(os.environ["DRAWN"], "a") as f:
        f.write(repr(x) + "\\n")
"""


def _drawn(tmp_path: Path, profile: str, run: int) -> list[str]:
    work = tmp_path / profile
    work.mkdir(exist_ok=True)
    shutil.copy(TESTS / "conftest.py", work / "conftest.py")
    (work / "test_draws.py").write_text(PROPERTY)
    out = tmp_path / f"{profile}-{run}.txt"
    env = {**os.environ, "HYPOTHESIS_PROFILE": profile, "DRAWN": str(out),
           "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}  # fmt: skip
    subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(work),
         "--rootdir", str(work)],
        env=env, cwd=work, check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    shutil.rmtree(work / ".hypothesis", ignore_errors=True)  # no replay from the database
    return out.read_text().splitlines()


def test_the_ci_profile_tries_the_same_examples_on_every_run(tmp_path: Path) -> None:
    first, second = _drawn(tmp_path, "ci", 1), _drawn(tmp_path, "ci", 2)
    assert len(first) > 10
    assert first == second
    assert _drawn(tmp_path, "dev", 1) != _drawn(tmp_path, "dev", 2)


def test_ci_selects_the_derandomised_profile() -> None:
    script = (TESTS.parent / ".ci" / "run").read_text()
    assert "export HYPOTHESIS_PROFILE=ci" in script
    assert script.index("HYPOTHESIS_PROFILE=ci") < script.index("make test")
