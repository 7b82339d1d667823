"""The run log keeps the last N rows, says when it dropped older ones, and writes the CLI's
trace CSV with the rule names in force at each row."""

from __future__ import annotations

import csv
import io

import numpy as np

from app.live.runlog import CHUNK_ROWS, RunLog, write_csv
from sim import layout as L


def rows(t0: int, n: int, rule: int = 0) -> np.ndarray:
    r = np.zeros((n, L.N_REC))
    r[:, L.R_T] = np.arange(t0, t0 + n) * 0.02
    r[:, L.R_RULE] = rule
    return r


def test_the_log_keeps_the_last_rows_and_says_it_dropped_some() -> None:
    log = RunLog(max_rows=3000)
    names = log.names_index(("a", "b"))
    for k in range(0, 5000, 7):
        log.append(rows(k, min(7, 5000 - k)), names, (0.0, 0.0), 1.5)
    kept = log.rows()
    assert len(log) == len(kept) == 3000 and log.truncated()
    assert np.array_equal(kept[:, L.R_T], np.arange(2000, 5000) * 0.02)
    assert sum(len(c) for c in log._chunks) <= 3000 + 2 * CHUNK_ROWS  # memory is bounded
    log.clear()
    assert len(log) == 0 and not log.truncated()


def test_the_csv_names_each_rows_rule_with_the_table_in_force_then() -> None:
    log = RunLog(max_rows=100)
    log.append(rows(0, 2, rule=1), log.names_index(("near", "far")), (0.0, 0.0), 1.5)
    log.append(rows(2, 2, rule=1), log.names_index(("left", "right")), (0.0, 0.0), 1.5)
    read = list(csv.DictReader(io.StringIO(write_csv(log.rows(), log.names))))
    assert [r["rule_name"] for r in read] == ["far", "far", "right", "right"]
    assert list(read[0])[: len(L.REC_FIELDS)] == list(L.REC_FIELDS)
