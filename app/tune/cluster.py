"""Candidates evaluated on a Dask cluster (`distributed`): a generation's candidates are split
into one share per worker, and each worker calls `sim.engine.evaluate_gains` on its share with
the search's cases (sent to every worker once). A candidate's metrics do not depend on which
other candidates share its kernel call, so the result is the local one, bit for bit."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sim.engine import Case, evaluate_gains

__all__ = ["ClusterError", "DaskEvaluator", "connect"]


class ClusterError(Exception):
    """A cluster that cannot be used: the message says which and why."""


def connect(address: str, timeout_s: float = 5.0) -> Any:
    """A `distributed.Client` of the scheduler at address (tcp://HOST:PORT) with at least one
    worker, or ClusterError within about timeout_s."""
    from distributed import Client

    if "://" not in address or not address.split("://", 1)[1]:
        raise ClusterError(f"{address!r} is not a scheduler address (tcp://HOST:PORT)")
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(
            f"no Dask scheduler answers at {address} within {timeout_s:g} s ({type(exc).__name__})"
        ) from None
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except (OSError, TimeoutError) as exc:
        client.close()
        raise ClusterError(f"the scheduler at {address} has no worker ({exc})") from None
    return client


class DaskEvaluator:
    """An `app.tune.search.Evaluator` over a Dask client's workers."""

    def __init__(self, client: Any, cases: Sequence[Case]) -> None:
        self.client = client
        self.workers = sorted(client.scheduler_info()["workers"])
        self.cases = client.scatter([list(cases)], broadcast=True)[0]

    def __call__(
        self,
        gains: np.ndarray,
        dthr: np.ndarray | None,
        athr: np.ndarray | None,
        pairs: np.ndarray | None = None,
    ) -> np.ndarray:
        shares = [s for s in np.array_split(np.arange(len(gains)), len(self.workers)) if len(s)]
        futures = [
            self.client.submit(
                evaluate_gains,
                self.cases,
                gains[idx],
                None if dthr is None else dthr[idx],
                None if athr is None else athr[idx],
                pairs=None if pairs is None else pairs[idx],
                workers=[w],
                allow_other_workers=True,
                pure=False,
            )
            for idx, w in zip(shares, self.workers, strict=False)
        ]
        return np.concatenate(self.client.gather(futures), axis=0)
