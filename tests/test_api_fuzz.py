"""Schema-based fuzzing of the whole REST API with schemathesis: for generated requests,
valid and invalid, no 5xx and every response (status, headers, body) as the OpenAPI schema
declares it. Deterministic (derandomized) and bounded by max_examples; `scripts/fuzz-long`
runs it longer and randomized (EXPERTPID_FUZZ_EXAMPLES, EXPERTPID_FUZZ_RANDOM=1)."""

from __future__ import annotations

import os
import tempfile
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.config import SchemathesisConfig

from app.main import create_app
from app.settings import Settings

MAX_EXAMPLES = int(os.environ.get("EXPERTPID_FUZZ_EXAMPLES", "40"))
DERANDOMIZE = os.environ.get("EXPERTPID_FUZZ_RANDOM") != "1"

_tmp = tempfile.TemporaryDirectory(prefix="expertpid-fuzz-")
# The fuzzer is one client sending thousands of requests: the per-client and per-address
# rates, quotas and paces (tested in test_limits.py, test_clients.py and test_pacing.py) are
# set out of its way.
app = create_app(
    Settings(
        db_url=f"sqlite:///{Path(_tmp.name) / 'fuzz.db'}",
        session_burst=1_000_000,
        check_burst=1_000_000,
        client_check_burst=1_000_000,
        client_max_sessions=10_000,
        address_max_sessions=10_000,
        client_requests_per_s=1e6,
        client_requests_burst=1_000_000,
        address_requests_per_s=1e6,
        address_requests_burst=1_000_000,
    )
)
# A request the schema allows may still be refused for reasons JSON Schema cannot state: the
# knowledge base's cross-field rules (thresholds ascending, table shape = thresholds, smoothing
# bands that fit), a stale If-Match (412) or one missing (428), an id that does not exist,
# a second tuning job of one client while its first runs (429: one at a time, by design).
# Those statuses count as an acceptable answer to schema-valid data; everything else
# (400, 405, 413, 415, any 5xx) does not.
#
# Each request may take up to REQUEST_TIMEOUT_S (schemathesis's default is 10 s). The checks
# and the run-log files run in worker processes at the lowest CPU priority (app.workers): the
# first check imports python-control in its worker (2.9 s on an idle machine), and on a CI
# machine whose two cores are busy with the suite's other pass, a nice-19 process gets a sliver
# of them, by design. A CI run timed out there once; the fuzzer tests conformance, not latency.
REQUEST_TIMEOUT_S = 300
config = SchemathesisConfig.from_dict(
    {
        "request-timeout": REQUEST_TIMEOUT_S,
        "checks": {
            "positive_data_acceptance": {
                "expected-statuses": ["2xx", "404", "409", "412", "422", "428", "429"]
            }
        },
    }
)
schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config)

CASES: Counter[str] = Counter()
STATUSES: Counter[int] = Counter()


@pytest.fixture(scope="module", autouse=True)
def report() -> Iterator[None]:
    yield
    print(
        f"\nschemathesis: {sum(CASES.values())} cases over {len(CASES)} operations; "
        f"statuses {dict(sorted(STATUSES.items()))}"
    )


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=DERANDOMIZE,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_api_conforms_to_its_schema(case: schemathesis.Case) -> None:
    CASES[case.operation.label] += 1
    response = case.call_and_validate()
    STATUSES[response.status_code] += 1
