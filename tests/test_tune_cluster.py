"""The Dask path: a real local cluster of two worker processes evaluates each generation's
candidates in two shares, and the search ends with the very knowledge base the local path
finds for the same seed."""

import dataclasses
import os

import pytest

from app.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster():
    """Its nannies set their workers' environment in this process's (os.environ.update: glibc's
    MALLOC_TRIM_THRESHOLD_, which every later child would inherit); it is put back after."""
    distributed = pytest.importorskip("distributed")
    environment = dict(os.environ)
    try:
        with distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None,
            scheduler_port=0,
        ) as c:  # fmt: skip
            yield c
    finally:
        os.environ.clear()
        os.environ.update(environment)


def test_the_dask_path_gives_the_local_result(cluster, tmp_path, capsys):
    args = ["tune", "--quiet", "--scenarios", "rear,random", "--seeds", "2", "--budget", "24",
            "--duration", "5", "--seed", "7"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "local.json")]) == 0
    assert main([*args, "--cluster", cluster.scheduler_address,
                 "--out", str(tmp_path / "dask.json")]) == 0  # fmt: skip
    capsys.readouterr()
    assert (tmp_path / "dask.json").read_bytes() == (tmp_path / "local.json").read_bytes()


def test_the_dask_evaluator_splits_a_generation_over_both_workers(cluster):
    import numpy as np

    import kb
    from app.tune.cluster import DaskEvaluator, connect
    from app.tune.search import TuneSpec, search_cases
    from sim.engine import evaluate_gains

    table = kb.default_document().to_table()
    cases, _ = search_cases(TuneSpec(scenarios=("rear",)), table, "expert-smooth")
    cases = [dataclasses.replace(c, duration_s=2.0) for c in cases]
    gains = np.stack([table.gains * f for f in (0.8, 1.0, 1.2, 1.5)])
    client = connect(cluster.scheduler_address, 10.0)
    try:
        ev = DaskEvaluator(client, cases)
        assert len(ev.workers) == 2
        got = ev(gains, None, None)
    finally:
        client.close()
    want = evaluate_gains(cases, gains)
    np.testing.assert_array_equal(got, want)
