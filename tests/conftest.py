"""The suite's hypothesis profiles, chosen by HYPOTHESIS_PROFILE (default "dev").

"ci" (what .ci/run selects) is derandomised: the examples are derived from each test's
source, so two runs of the same commit try the same inputs and a failure in CI is the same
failure on a laptop. "dev" draws new examples each run (more of the input space over time)."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

PROFILE_ENV = "HYPOTHESIS_PROFILE"

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,  # a shared CI machine's pauses are not the code's
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("dev", deadline=None)
settings.load_profile(os.environ.get(PROFILE_ENV, "dev"))

SLOW_MODULES = ("test_docker", "test_api_fuzz")
"""Modules slow as a whole (images, a schema fuzzer) that mark no test themselves: marked
`slow` here, so that `make test-fast` (pytest -m "not slow") leaves them out. `make test`
runs everything."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.stem in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
