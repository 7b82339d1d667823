"""The benchmark's references and figures: the numpy reference is the same model as the kernel
(so the speed-up compares two programs of one model), and the bench's figures add up."""

import numpy as np

import kb
from app import numpy_reference
from app.bench import run_bench
from sim import controllers as C
from sim import target
from sim.engine import Batch, Case

TABLE = kb.default_document().to_table()


def test_the_numpy_reference_follows_the_kernels_trajectories():
    cases = [Case(target.random_motion(i), C.expert_smooth(TABLE), seed=i, duration_s=8.0)
             for i in range(24)]  # fmt: skip
    ref = numpy_reference.run(cases, 400)
    batch = Batch(cases)
    got = batch.run()
    assert np.allclose(ref["x"], batch.state[:, 0], rtol=0, atol=1e-9)
    assert np.allclose(ref["y"], batch.state[:, 1], rtol=0, atol=1e-9)
    assert np.allclose(ref["average_deviation_m"], [m.average_deviation_m for m in got],
                       rtol=1e-9)  # fmt: skip
    assert np.array_equal(ref["rule_switches"], [m.rule_switches for m in got])
    assert np.allclose(ref["max_jump_angular"], [m.max_control_jump["angular"] for m in got],
                       rtol=1e-7)  # fmt: skip


def test_the_bench_figures_are_the_work_done_over_the_time_it_took():
    r = run_bench(64, 50, cold_start=False)
    assert r["scenarios"] == 64 and r["steps"] == 50
    assert r["robot_steps_per_s"] * r["batch_seconds"] == np.float64(64 * 50) or abs(
        r["robot_steps_per_s"] * r["batch_seconds"] - 64 * 50) < 1e-6  # fmt: skip
    assert r["speedup_vs_numpy"] == r["robot_steps_per_s"] / r["numpy_robot_steps_per_s"]
    assert r["speedup_vs_interpreted"] == (
        r["robot_steps_per_s"] / r["interpreted_robot_steps_per_s"])  # fmt: skip
    assert r["live_tick_us"]["robots"] == 60 and r["live_tick_us"]["slots"] == 64
    mem = list(r["memory_peak_bytes"].values())
    assert r["memory_ratio_10x_steps"] == mem[1] / mem[0]
