"""A session stepped live (the loop on a fake clock) runs exactly the batch engine's case:
its run log equals `expertpid run --trace`, bit for bit, and so do its metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from live_support import FakeClock

import kb
from app.cli import main
from app.live.loop import TickLoop
from app.live.runlog import csv_pieces, write_csv
from app.live.sessions import KnowledgeBase, SessionManager
from app.options import RunOptions
from sim import layout as L
from sim.engine import simulate
from sim.scenarios import build_case
from sim.target import resolve


def table1() -> KnowledgeBase:
    return KnowledgeBase(kb.default_document().to_table(), "Table 1", "default", 1)


@pytest.mark.parametrize(
    ("options", "argv"),
    [
        ({"scenario": "rear", "duration_s": 20.0}, ["--scenario", "rear"]),
        (
            {"scenario": "random", "seed": 3, "controller": "expert", "duration_s": 8.0,
             "pose_noise_m": 0.01, "latency_s": 0.04, "offset": (0.5, -0.5)},
            ["--scenario", "random", "--seed", "3", "--controller", "expert", "--duration", "8",
             "--pose-noise", "0.01", "--latency", "0.04", "--offset", "0.5,-0.5"],
        ),
    ],
)  # fmt: skip
def test_a_live_session_gives_the_trajectory_of_expertpid_run(
    options: dict, argv: list[str], tmp_path: Path
) -> None:
    opts = RunOptions.model_validate(options)
    clock = FakeClock()
    manager = SessionManager(0.02, clock=clock)
    rec, _ = manager.create(opts, 1.0, table1())
    manager.start(rec.id)  # both applied by the first tick, before it steps
    loop = TickLoop(0.02, manager.tick, clock=clock, sleep=clock.sleep)
    n = round(opts.duration_s / 0.02)
    loop.run(max_ticks=n + 5)  # the case ends at its duration: the session pauses there
    s = manager.read(rec.id).view
    assert s.state == "paused"
    rows = s.log.rows()
    assert len(rows) == n

    spec = opts.to_run_spec()
    batch = simulate(build_case(spec, table1().table, resolve(spec.scenario, spec.seed)))
    expected = np.column_stack([batch.trace.columns[f] for f in L.REC_FIELDS])
    assert np.array_equal(rows[:, : L.N_REC], expected)  # bit for bit
    slot = manager.world.pool.slots[0]
    assert manager.world.pool.metrics_of(slot) == batch.metrics
    as_json = {k: v for k, v in batch.metrics.to_dict().items()}
    assert manager.metrics([s])[0] == as_json  # what frames carry: Metrics.to_dict()

    trace = tmp_path / "trace.csv"
    assert main(["run", *argv, "--trace", str(trace)]) == 0
    assert write_csv(rows, s.log.names).encode() == trace.read_bytes()
    # and the file a download streams, piece by piece, is the same file
    pieces = list(csv_pieces(s.log.blocks(rows=300), s.log.names))
    assert len(pieces) > 1 and b"".join(pieces) == trace.read_bytes()


def test_at_half_speed_a_session_advances_every_other_tick() -> None:
    clock = FakeClock()
    manager = SessionManager(0.02, clock=clock)
    s, _ = manager.create(RunOptions(), 0.5, table1())
    manager.start(s.id)
    fast, _ = manager.create(RunOptions(), 10.0, table1())
    manager.start(fast.id)
    TickLoop(0.02, manager.tick, clock=clock, sleep=clock.sleep).run(max_ticks=100)
    assert len(manager.read(s.id).view.log) == 50
    assert len(manager.read(fast.id).view.log) == 1000
