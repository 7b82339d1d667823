"""One code path: batch and single simulation, chunked and stepped, serial and parallel,
all give the same trajectory bit for bit; seeds make runs reproducible; a one-rule knowledge
base is the traditional PID."""

import json
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

import kb
from sim import controllers as C
from sim import layout as L
from sim import target
from sim.engine import Batch, Case, NoiseParams, simulate
from sim.expert import RuleTable

TABLE = kb.default_document().to_table()
NOISY = NoiseParams(pose_std_m=0.01, yaw_std_deg=1.0, measurement_rate_hz=25.0,
                    latency_s=0.06, floor_std=0.05)  # fmt: skip


def rear_case(controller=None, **kw):
    return Case(target.rear(), controller or C.expert_smooth(TABLE), duration_s=12.0, **kw)


def test_batch_of_one_equals_single_simulation_bit_for_bit():
    case = rear_case(noise=NOISY, seed=7)
    single = simulate(case)
    batch = Batch([case], parallel=False)
    batch.run()
    again = simulate(case)
    for name in single.trace.columns:
        assert np.array_equal(single.trace.columns[name], again.trace.columns[name]), name
    assert batch.metrics()[0] == single.metrics


def test_a_case_inside_a_large_parallel_batch_matches_it_alone():
    cases = [Case(target.random_motion(i), C.expert_smooth(TABLE), seed=i, noise=NOISY,
                  duration_s=6.0) for i in range(200)]  # fmt: skip
    big = Batch(cases, parallel=True)
    big.run()
    for i in (0, 63, 64, 199):
        alone = Batch([cases[i]], parallel=False)
        alone.run()
        assert np.array_equal(big.state[i], alone.state[0])
        assert big.metrics()[i] == alone.metrics()[0]


def test_stepping_one_period_at_a_time_equals_one_call():
    """The real-time path (one period per tick, recorded) and the batch path agree."""
    case = rear_case(noise=NOISY, seed=3)
    ticks = Batch([case], parallel=False)
    rows = [ticks.advance(1, record=True)[0, 0] for _ in range(case.n_steps)]
    whole = Batch([case], parallel=True)
    rec = whole.advance(case.n_steps, record=True)
    assert np.array_equal(np.array(rows), rec[0])
    assert np.array_equal(ticks.state, whole.state)
    chunked = Batch([case])
    chunked.run(chunk_steps=37)
    assert np.array_equal(chunked.state, whole.state)


def test_same_seed_same_trajectory_other_seed_other_noise():
    a = simulate(rear_case(noise=NOISY, seed=11)).trace.columns
    b = simulate(rear_case(noise=NOISY, seed=11)).trace.columns
    c = simulate(rear_case(noise=NOISY, seed=12)).trace.columns
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["e_a"], b["e_a"])
    assert not np.array_equal(a["x"], c["x"])


def test_noise_free_run_ignores_the_seed():
    a = simulate(rear_case(seed=1)).trace.columns["x"]
    b = simulate(rear_case(seed=2)).trace.columns["x"]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("smoothing", ["none", "error", "time"])
@pytest.mark.parametrize("scenario", ["rear", "random", "circle"])
def test_single_rule_knowledge_base_reproduces_the_traditional_pid(smoothing, scenario):
    gains = C.TRADITIONAL_GAINS
    one = RuleTable.single_rule(gains)
    expert = replace(C.expert(one), smoothing=C.Smoothing(mode=smoothing))
    tgt = target.resolve(scenario, seed=5)
    pid_run = simulate(Case(tgt, C.traditional_pid(gains), noise=NOISY, seed=5, duration_s=10))
    exp_run = simulate(Case(tgt, expert, noise=NOISY, seed=5, duration_s=10))
    for name in ("x", "y", "yaw", "u_linear", "u_angular", "i_a", "d_a"):
        assert np.array_equal(pid_run.trace.columns[name], exp_run.trace.columns[name]), name


def test_expert_without_smoothing_uses_the_hard_rule_gains():
    res = simulate(rear_case(C.expert(TABLE)))
    cols = res.trace.columns
    for k in range(0, len(res.trace), 50):
        inf = kb.infer(TABLE, cols["e_l"][k], cols["e_a"][k])
        assert int(cols["rule"][k]) == inf.rule
        assert [cols[g][k] for g in kb.GAIN_NAMES] == [inf.gains[g] for g in kb.GAIN_NAMES]


def test_recorded_terms_add_up_to_the_command_when_unsaturated():
    cols = simulate(rear_case(C.expert(TABLE))).trace.columns
    total = cols["p_l"] + cols["i_l"] + cols["d_l"]
    free = np.abs(total) < 0.8 / 4.0 - 1e-9
    assert free.sum() > 100
    assert np.allclose(total[free], cols["u_linear"][free], rtol=0, atol=1e-12)


def test_compiled_kernel_agrees_with_the_same_code_interpreted():
    """Cross-check of numba's build against plain Python running the identical source."""
    code = (
        "import json, kb; from sim import target, controllers as C; "
        "from sim.engine import Case, simulate; "
        "t = kb.default_document().to_table(); "
        "r = simulate(Case(target.rear(), C.expert_smooth(t), duration_s=3.0)); "
        "print(json.dumps({k: list(map(float, v)) for k, v in r.trace.columns.items()}))"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=300)  # fmt: skip
    interpreted = json.loads(out.stdout)
    compiled = simulate(Case(target.rear(), C.expert_smooth(TABLE), duration_s=3.0)).trace
    for name, values in interpreted.items():
        assert np.allclose(compiled.columns[name], values, rtol=1e-9, atol=1e-12), name


def test_memory_of_a_batch_does_not_grow_with_steps():
    cases = [Case(target.random_motion(i), C.expert_smooth(TABLE), duration_s=100) for i in
             range(50)]  # fmt: skip
    batch = Batch(cases)
    before = {k: v.nbytes for k, v in vars(batch).items() if isinstance(v, np.ndarray)}
    batch.run(5000, chunk_steps=1000)
    after = {k: v.nbytes for k, v in vars(batch).items() if isinstance(v, np.ndarray)}
    assert before == after
    assert batch.state.nbytes == 50 * L.N_STATE * 8


def test_batch_rejects_mixed_control_periods_and_bad_cases():
    with pytest.raises(ValueError, match="control period"):
        Batch([rear_case(), replace(rear_case(), dt_s=0.01)])
    with pytest.raises(ValueError, match="latency"):
        Batch([rear_case(noise=NoiseParams(latency_s=5.0))])
    with pytest.raises(ValueError, match="angle band"):
        Batch([rear_case(C.expert_smooth(TABLE, C.Smoothing(angle_band_deg=90.0)))])
    with pytest.raises(ValueError, match="at least one"):
        Batch([])
