"""What every test shares: the hypothesis profiles, the slow marks of whole modules, and the
Host names the in-process apps serve.

The hypothesis profile is chosen by HYPOTHESIS_PROFILE (default "dev"). "ci" (what .ci/run
selects) is derandomised: the examples are derived from each test's source, so two runs of
the same commit try the same inputs and a failure in CI is the same failure on a laptop.
"dev" draws new examples each run (more of the input space over time).

Starlette's TestClient sends `Host: testserver`, which the Host check (app.middleware.HostCheck)
refuses by default on a server bound to loopback: the apps the tests build in this process
serve that name too. Servers started as processes (tests/library_support.ServerProcess) get
no EXPERTPID_* variable from here and run with the real defaults; the tests of the Host rule
itself pass `allowed_hosts` explicitly. Likewise a TestClient keeps the client cookie, so
each in-process app's test is one client making many sessions and runs: the per-client
session and run quotas are set out of their way here (not the one tuning job, which
tests/test_tune_api.py checks); tests/test_clients.py checks them against real servers.

`make test` runs the suite in two passes: the tests not marked `serial` spread over
processes (pytest-xdist; each worker has its own PostgreSQL database,
tests/library_support.worker_database), then the `serial` ones in one process."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

TEST_HOSTS = "testserver,localhost,127.0.0.1,[::1]"
os.environ.setdefault("EXPERTPID_ALLOWED_HOSTS", TEST_HOSTS)
for _name, _value in (
    ("EXPERTPID_CLIENT_MAX_SESSIONS", "10000"),
    ("EXPERTPID_CLIENT_CHECK_BURST", "1000000"),
):
    os.environ.setdefault(_name, _value)

PROFILE_ENV = "HYPOTHESIS_PROFILE"

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,  # a shared CI machine's pauses are not the code's
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
# derandomize=False said, not inherited: with CI set in the environment, hypothesis's own
# defaults are derandomised, and "dev" would then draw the same examples every run.
settings.register_profile("dev", derandomize=False, deadline=None)
settings.load_profile(os.environ.get(PROFILE_ENV, "dev"))

SLOW_MODULES = ("test_docker", "test_api_fuzz")
"""Modules slow as a whole (images, a schema fuzzer) that mark no test themselves: marked
`slow` here, so that `make test-fast` (pytest -m "not slow") leaves them out. `make test`
runs everything."""


SERIAL_MODULES = (
    "test_live_websockets",
    "test_live_isolation",
    "test_live_telemetry",
    "test_live_view",
    "test_live_viewhost",
    "test_server_limits",
    "test_view_browser",
    "test_watch",
    "test_ros2_loop",
    "test_ros2_node",
)
"""Modules whose tests measure time on a real server (frames per window, a tick's lateness,
a deadline's instant, a ROS 2 period): marked `serial`, so that `make test` runs them after the
tests it spreads over processes (pytest-xdist), alone on the machine."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.path.stem in SLOW_MODULES:
            item.add_marker(pytest.mark.slow)
        if item.path.stem in SERIAL_MODULES:
            item.add_marker(pytest.mark.serial)
