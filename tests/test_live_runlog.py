"""The run log keeps the last N rows, says when it dropped older ones, and writes the CLI's
trace CSV with the rule names in force at each row. Its full chunks are written to disk by the
log writer's thread, never by the one appending (the tick): a disk that stalls or fails costs
memory, not an append, and no row is lost or read wrong meanwhile."""

from __future__ import annotations

import csv
import errno
import io
import threading

import numpy as np
import pytest

from app.live import runlog
from app.live.runlog import (
    CHUNK_BYTES,
    CHUNK_ROWS,
    SPARE_CHUNKS,
    LogMovedOn,
    LogWriter,
    Ring,
    RunLog,
    write_csv,
)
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
    runlog.WRITER.drain()
    assert log.in_memory_rows() <= CHUNK_ROWS  # the full chunks are on disk
    log.clear()
    assert len(log) == 0 and not log.truncated()


def test_the_csv_names_each_rows_rule_with_the_table_in_force_then() -> None:
    log = RunLog(max_rows=100)
    log.append(rows(0, 2, rule=1), log.names_index(("near", "far")), (0.0, 0.0), 1.5)
    log.append(rows(2, 2, rule=1), log.names_index(("left", "right")), (0.0, 0.0), 1.5)
    read = list(csv.DictReader(io.StringIO(write_csv(log.rows(), log.names))))
    assert [r["rule_name"] for r in read] == ["far", "far", "right", "right"]
    assert list(read[0])[: len(L.REC_FIELDS)] == list(L.REC_FIELDS)


def _appended(log: RunLog, t0: int, n: int, piece: int = 37) -> None:
    names = log.names_index(("a", "b"))
    for k in range(t0, t0 + n, piece):
        log.append(rows(k, min(piece, t0 + n - k)), names, (0.5, -0.5), 2.0)


def test_a_long_log_keeps_one_chunk_in_memory_and_the_rest_on_disk_in_its_bound() -> None:
    log = RunLog(max_rows=3000)
    _appended(log, 0, 20 * CHUNK_ROWS + 123)
    kept = log.rows()
    # The last 3,000 rows in order, as the appended rows say (not read back through the log).
    assert np.array_equal(
        kept[:, L.R_T], np.arange(20 * CHUNK_ROWS + 123 - 3000, 20 * CHUNK_ROWS + 123) * 0.02
    )
    assert np.all(kept[:, L.N_REC + 1] == 0.5) and np.all(kept[:, L.N_REC + 3] == 2.0)
    runlog.WRITER.drain()
    assert log.in_memory_rows() == CHUNK_ROWS  # one chunk, being filled
    slots = -(-3000 // CHUNK_ROWS) + 1 + SPARE_CHUNKS
    assert 0 < log.disk_bytes() <= slots * CHUNK_BYTES  # the file is a ring, it does not grow
    view = log.view()
    assert view.first_t() == kept[0, L.R_T] and view.last_t() == kept[-1, L.R_T]


def test_a_view_reads_its_rows_as_the_log_runs_on_and_is_refused_once_written_over() -> None:
    log = RunLog(max_rows=2 * CHUNK_ROWS)
    _appended(log, 0, 3 * CHUNK_ROWS + 10)
    view = log.view()
    before = view.rows()
    # The tick runs on: its spare slots keep the view's chunks readable for a while ...
    _appended(log, 3 * CHUNK_ROWS + 10, (SPARE_CHUNKS - 1) * CHUNK_ROWS)
    assert np.array_equal(view.rows(), before)
    # ... and then they are written over: refused, never answered with other rows.
    _appended(log, (SPARE_CHUNKS + 2) * CHUNK_ROWS + 10, 4 * CHUNK_ROWS)
    # (A chunk the log writer has not yet written is read from memory, its own rows: on a busy
    # machine the writer may lag, so it is waited for here.)
    runlog.WRITER.drain()
    with pytest.raises(LogMovedOn):
        view.rows()
    assert log.view().rows()[-1, L.R_T] == ((SPARE_CHUNKS + 6) * CHUNK_ROWS + 9) * 0.02


def test_after_a_reset_the_log_reads_the_new_run_only() -> None:
    log = RunLog(max_rows=3 * CHUNK_ROWS)
    _appended(log, 0, 5 * CHUNK_ROWS)
    log.clear()
    _appended(log, 10_000, 2 * CHUNK_ROWS + 5)
    assert np.array_equal(
        log.rows()[:, L.R_T], np.arange(10_000, 10_000 + 2 * CHUNK_ROWS + 5) * 0.02
    )


def test_a_download_of_a_view_written_over_is_a_503_and_gives_its_place_back() -> None:
    from app.api.sessions import _log_blocks
    from app.errors import ApiError
    from app.live.downloads import Downloads

    log = RunLog(max_rows=CHUNK_ROWS)
    _appended(log, 0, 2 * CHUNK_ROWS)
    view = log.view()
    _appended(log, 2 * CHUNK_ROWS, (SPARE_CHUNKS + 4) * CHUNK_ROWS)
    downloads = Downloads(open_at_once=1)
    downloads.admit()
    with pytest.raises(ApiError) as refused:
        _log_blocks(view, downloads)
    assert refused.value.status == 503 and "moved on" in refused.value.problems[0]
    downloads.admit()  # its place was given back: a second download is admitted
    assert np.array_equal(np.concatenate(_log_blocks(log.view(), downloads)), log.rows())


@pytest.fixture
def writer(monkeypatch: pytest.MonkeyPatch) -> LogWriter:
    own = LogWriter()
    monkeypatch.setattr(runlog, "WRITER", own)
    return own


def test_a_stalled_disk_holds_the_chunks_in_memory_and_never_the_append(
    writer: LogWriter, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = threading.Event()
    real_write = Ring.write
    writers: set[str] = set()

    def stalled(ring: Ring, k: int, chunk: np.ndarray) -> None:
        writers.add(threading.current_thread().name)
        disk.wait(60)
        real_write(ring, k, chunk)

    monkeypatch.setattr(Ring, "write", stalled)
    log = RunLog(max_rows=8 * CHUNK_ROWS)
    appended = threading.Thread(target=_appended, args=(log, 0, 5 * CHUNK_ROWS + 10))
    appended.start()
    appended.join(30)
    assert not appended.is_alive()  # every append returned while the disk did not answer
    expected = np.arange(0, 5 * CHUNK_ROWS + 10) * 0.02
    assert np.array_equal(log.rows()[:, L.R_T], expected)  # read from memory meanwhile
    assert writer.waiting() == 5 and log.in_memory_rows() == 6 * CHUNK_ROWS
    disk.set()
    writer.drain()
    assert writers == {"expertpid-log-writer"}
    assert log.in_memory_rows() == CHUNK_ROWS and log.disk_bytes() == 5 * CHUNK_BYTES
    assert np.array_equal(log.rows()[:, L.R_T], expected)  # and now from the file


def test_a_chunk_the_disk_refuses_stays_readable_in_memory(
    writer: LogWriter, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full(ring: Ring, k: int, chunk: np.ndarray) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Ring, "write", full)
    log = RunLog(max_rows=4 * CHUNK_ROWS)
    _appended(log, 0, 3 * CHUNK_ROWS)
    writer.drain()
    assert writer.failed == 3 and log.disk_bytes() == 0
    assert np.array_equal(log.rows()[:, L.R_T], np.arange(0, 3 * CHUNK_ROWS) * 0.02)
