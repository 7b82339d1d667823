"""The checks of a knowledge base (kb/check.py): each cell's linear model is the simulator's
(a kernel run of a small step inside a cell), a cell made unstable is named with its pole, a
boundary's predicted jump matches the jump a kernel run crossing it measures, and Table 1's
known properties (the cells the paper's text lost) are reported."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

import kb
from kb.check import CheckSettings, check_document, predicted_jump, step_error
from kb.document import DEFAULT_PATH
from sim import layout as L
from sim.controllers import Smoothing, expert
from sim.engine import Case, NoiseParams, Pool, simulate
from sim.expert import RuleTable
from sim.target import hold
from sim.vehicle import VehicleParams

TABLE1 = kb.default_document()
E_L = L.REC_FIELDS.index("e_l")
E_A = L.REC_FIELDS.index("e_a")


def rule(name: str, angular: tuple[float, ...], linear: tuple[float, ...]) -> dict[str, Any]:
    keys = ("kp", "ki", "kd")
    return {"name": name, "angular": dict(zip(keys, angular, strict=True)),
            "linear": dict(zip(keys, linear, strict=True))}  # fmt: skip


def document(
    rules: list[list[dict[str, Any]]], distance: Sequence[float] = (), angle: Sequence[float] = ()
) -> kb.KnowledgeBaseDocument:
    return kb.validate_document({
        "name": "test", "distance_thresholds_m": list(distance),
        "distance_boundaries": ["below"] * len(distance), "angle_thresholds_deg": list(angle),
        "angle_boundaries": ["below"] * len(angle), "rules": rules,
    })  # fmt: skip


def with_gain(row: int, col: int, path: str, value: float) -> kb.KnowledgeBaseDocument:
    data = TABLE1.model_dump(mode="json")
    channel, term = path.split(".")
    data["rules"][row][col][channel][term] = value
    return kb.validate_document(data)


def kernel_step(table: RuleTable, start: tuple[float, float], to: tuple[float, float],
                steps: int, noise: NoiseParams | None = None, substeps: int = 1
                ) -> np.ndarray:  # fmt: skip
    """The records of a kernel run at rest on a held target that then steps to `to`."""
    case = Case(target=hold(*start), controller=expert(table), duration_s=math.inf,
                noise=noise or NoiseParams(), substeps=substeps)  # fmt: skip
    pool = Pool(1)
    slot = pool.add(case)
    pool.advance(5)
    pool.set_target_position(slot, *to)
    rec = pool.advance(steps, record=True)
    assert rec is not None
    return rec[slot]


# --- the model is the simulator's -------------------------------------------------------


@pytest.mark.parametrize("latency_s, substeps", [(0.0, 1), (0.06, 1), (0.0, 4)])
def test_linear_channel_model_follows_a_kernel_run_of_a_small_step(
    latency_s: float, substeps: int
) -> None:
    # near-ahead's linear channel: 2 cm ahead, straight on, far from saturation.
    noise = NoiseParams(latency_s=latency_s)
    rec = kernel_step(TABLE1.table, (0.0, 0.0), (0.02, 0.0), 400, noise, substeps)
    kp, ki, kd = TABLE1.table.gains[0, 0, 3:]
    model = 0.02 * step_error(kp, ki, kd, CheckSettings(noise=noise, substeps=substeps), 400)
    assert np.max(np.abs(rec[:, E_A])) == 0.0  # the channels are decoupled on this run
    assert np.max(np.abs(rec[:, E_L] - model)) < 1e-3 * 0.02
    if latency_s == 0.0 and substeps == 1:
        # The reported settling time is when the kernel's error enters 2 % of the step for good.
        [near_ahead] = [c for c in check_document(TABLE1).cells if c.name == "near-ahead"]
        outside = np.flatnonzero(np.abs(rec[:, E_L]) > 0.02 * 0.02)
        assert near_ahead.linear.settling_time_s is not None
        assert abs(near_ahead.linear.settling_time_s - (outside[-1] + 1) * 0.02) <= 0.02 + 1e-9


def test_angular_channel_model_follows_a_kernel_run_of_a_small_step() -> None:
    # near-ahead's angular PID (with its integral and filtered derivative), on a robot that
    # only turns: the bearing steps by 2 deg.
    g = TABLE1.table.gains[0, 0].copy()
    g[3:] = 0.0
    th = math.radians(2.0)
    rec = kernel_step(RuleTable.single_rule(tuple(g), "turn"), (1.0, 0.0),
                      (math.cos(th), math.sin(th)), 600)  # fmt: skip
    model = th * step_error(*g[:3], CheckSettings(), 600)
    assert abs(model[-1]) < 0.05 * th  # the run covers the settling
    assert np.max(np.abs(rec[:, E_A] - model)) < 1e-3 * th


# --- stability --------------------------------------------------------------------------


def characteristic_roots(kp: float, v: VehicleParams, dt: float) -> np.ndarray:
    """Closed-loop poles of a P-only channel, from the difference equations by hand:
    v' = a v + (1-a) k u, x' = x + dt/2 (v + v'), u = kp (r - x), so
    (z - a)(z - 1) + kp k dt (1 - a)/2 (z + 1) = 0."""
    a = math.exp(-dt / v.wheel_tau_s)
    c = kp * v.command_scale * dt * (1.0 - a) / 2.0
    return np.roots([1.0, -(1.0 + a) + c, a + c])


def test_a_cell_made_unstable_by_hand_is_named_with_its_pole() -> None:
    doc = with_gain(1, 2, "angular.kp", 30.0)  # mid-behind: P only (ki = kd = 0 there)
    report = check_document(doc)
    [bad] = [f for f in report.findings if f.kind == "stability"]
    assert bad.severity == "error"
    assert "mid-behind" in bad.where and "angular" in bad.where
    roots = characteristic_roots(30.0, VehicleParams(), 0.02)
    worst = roots[np.argmax(np.abs(roots))]
    assert abs(worst) > 1.0
    assert bad.numbers["pole_magnitude"] == pytest.approx(abs(worst), rel=1e-9)
    assert f"{abs(worst):.4g}" in bad.message
    cell = next(c for c in report.cells if c.name == "mid-behind")
    assert not cell.angular.stable and cell.linear.stable
    # Its neighbours, and every other cell, stay stable.
    assert all(c.angular.stable and c.linear.stable for c in report.cells if c is not cell)


def test_the_gain_margin_is_the_factor_to_the_stability_edge() -> None:
    # P-only: kp times the gain margin puts a root on the unit circle.
    report = check_document(TABLE1)
    loop = next(c for c in report.cells if c.name == "mid-behind").angular
    assert loop.gain_margin is not None
    edge = characteristic_roots(loop.kp * loop.gain_margin, VehicleParams(), 0.02)
    assert np.max(np.abs(edge)) == pytest.approx(1.0, abs=1e-9)


def test_table1_is_stable_and_well_damped_in_every_cell() -> None:
    report = check_document(TABLE1)
    assert len(report.cells) == 9
    assert not [f for f in report.findings if f.kind in ("stability", "damping")]
    assert all(c.angular.least_damping and c.angular.least_damping > 0.3 for c in report.cells)


def test_a_poorly_damped_cell_is_named_with_its_damping() -> None:
    # Sixteen times the angular kp of mid-behind: stable (the margin is about 42) but ringing.
    report = check_document(with_gain(1, 2, "angular.kp", 0.6 * 16))
    [weak] = [f for f in report.findings if f.kind == "damping"]
    assert weak.severity == "warning" and "mid-behind" in weak.where
    loop = next(c for c in report.cells if c.name == "mid-behind").angular
    assert loop.stable and loop.least_damping is not None and loop.least_damping < 0.3
    roots = characteristic_roots(0.6 * 16, VehicleParams(), 0.02)
    s = np.log(roots.astype(complex)) / 0.02
    assert loop.least_damping == pytest.approx(float(np.min(-s.real / np.abs(s))), rel=1e-6)


# --- jumps at boundaries ----------------------------------------------------------------


def test_predicted_jump_is_the_clamped_p_terms_difference() -> None:
    # At 3 m Table 1's linear kp 0.18 and 0.2 both saturate at 0.2 units: no jump.
    assert predicted_jump(0.18, 0.2, 3.0, 3.0, 0.2) == (0.0, 3.0)
    # Over a range the largest jump is where the larger gain reaches the limit.
    jump, at = predicted_jump(0.18, 0.15, 0.0, 3.0, 0.2)
    assert at == pytest.approx(0.2 / 0.18) and jump == pytest.approx(0.2 - 0.15 * 0.2 / 0.18)
    grid = np.linspace(0.0, 3.0, 30001)
    brute = np.max(np.abs(np.clip(0.18 * grid, -0.2, 0.2) - np.clip(0.15 * grid, -0.2, 0.2)))
    assert jump >= brute and jump == pytest.approx(brute, abs=0.15 * 1e-4)  # grid step 1e-4


JUMP_CASES = [
    pytest.param(  # |e_a| = 30 deg: the robot turns toward a target 70 deg to its left
        document(
            [[rule("gentle", (0.2, 0, 0), (0, 0, 0)), rule("hard", (0.6, 0, 0), (0, 0, 0))]],
            angle=[30.0],
        ),
        (2 * math.cos(math.radians(70)), 2 * math.sin(math.radians(70))),
        "angular",
        id="angle boundary, angular channel",
    ),
    pytest.param(  # e_l = 0.5 m: the robot drives onto a target 1.2 m ahead
        document(
            [[rule("slow", (0, 0, 0), (0.1, 0, 0))], [rule("fast", (0, 0, 0), (0.35, 0, 0))]],
            distance=[0.5],
        ),
        (1.2, 0.0),
        "linear",
        id="distance boundary, linear channel",
    ),
]


@pytest.mark.parametrize("doc, target, channel", JUMP_CASES)
def test_a_large_gain_step_is_named_with_the_jump_a_kernel_run_measures(
    doc: kb.KnowledgeBaseDocument, target: tuple[float, float], channel: str
) -> None:
    report = check_document(doc, CheckSettings(controller="expert"))
    [jump] = [f for f in report.findings if f.kind == "jump"]
    assert jump.severity == "warning"
    [b] = report.boundaries
    predicted = b.jump_angular if channel == "angular" else b.jump_linear
    assert jump.numbers[f"jump_{channel}"] == predicted and f"{predicted:.3g}" in jump.message
    run = simulate(Case(target=hold(*target), controller=expert(doc.table), duration_s=4.0))
    assert run.metrics.rule_switches == 1
    measured = run.metrics.max_switch_jump[channel]  # type: ignore[index]
    assert measured == pytest.approx(predicted, rel=0.2)


def test_smoothing_in_force_turns_a_jump_into_a_note() -> None:
    doc = JUMP_CASES[0].values[0]
    for mode in ("error", "time"):
        settings = CheckSettings(controller="expert-smooth", smoothing=Smoothing(mode))
        [jump] = [f for f in check_document(doc, settings).findings if f.kind == "jump"]
        assert jump.severity == "info" and settings.smoothing.mode in jump.message
    no_band = CheckSettings(controller="expert-smooth", smoothing=Smoothing("error", 1.0, 0.0))
    [jump] = [f for f in check_document(doc, no_band).findings if f.kind == "jump"]
    assert jump.severity == "warning"
    fixed = check_document(doc, CheckSettings(controller="pid"))  # reads no cell's gains
    assert fixed.switching == "fixed" and not [f for f in fixed.findings if f.kind == "jump"]
    loose = CheckSettings(controller="expert", jump_fraction=0.5)  # 0.21 units < 0.375
    assert not [f for f in check_document(doc, loose).findings if f.kind == "jump"]


# --- chattering, monotonicity, inferred cells -------------------------------------------


def test_noise_across_a_boundary_without_a_band_is_a_chattering_risk() -> None:
    noisy = NoiseParams(pose_std_m=0.01, yaw_std_deg=0.5)
    hard = check_document(TABLE1, CheckSettings(controller="expert", noise=noisy))
    chatter = {f.where: f for f in hard.findings if f.kind == "chattering"}
    # Where crossing Table 1's boundaries changes a command (worked by hand): at 60 deg the
    # angular kp goes 0.3 -> 0.4 in every row (0.31 -> 0.42 units, under the 0.75 limit); at
    # 120 deg both angular commands saturate, and only the near row's linear kp change
    # (0.15 -> 0.1) acts below the 0.2 limit; at 3 m and 5 m the angular gains are equal and
    # both linear commands saturate (kp e_l >= 0.54).
    assert set(chatter) == {
        "boundary |e_a| = 60 deg between near-ahead and near-side",
        "boundary |e_a| = 60 deg between mid-ahead and mid-side",
        "boundary |e_a| = 60 deg between far-ahead and far-side",
        "boundary |e_a| = 120 deg between near-side and near-behind",
    }
    near = chatter["boundary |e_a| = 60 deg between near-ahead and near-side"]
    # The bearing's noise at the row's middle (1.5 m): the yaw's and the two positions'.
    expected = math.degrees(math.hypot(math.radians(0.5), math.sqrt(2) * 0.01 / 1.5))
    assert near.severity == "warning" and near.numbers["noise_std"] == pytest.approx(expected)
    one_axis = document([[rule("slow", (0, 0, 0), (0.1, 0, 0))],
                         [rule("fast", (0, 0, 0), (0.35, 0, 0))]], distance=[0.5])  # fmt: skip
    [f] = [f for f in check_document(one_axis, CheckSettings(controller="expert", noise=noisy))
           .findings if f.kind == "chattering"]  # fmt: skip
    assert f.numbers["noise_std"] == pytest.approx(math.sqrt(2) * 0.01)  # e_l: two positions
    banded = check_document(TABLE1, CheckSettings(controller="expert-smooth", noise=noisy))
    assert not [f for f in banded.findings if f.kind == "chattering"]
    quiet = check_document(TABLE1, CheckSettings(controller="expert"))
    assert not [f for f in quiet.findings if f.kind == "chattering"]


def test_a_gain_that_falls_with_distance_is_named() -> None:
    doc = with_gain(2, 1, "linear.kp", 0.1)  # far-side slower than mid-side (0.18)
    [mono] = [f for f in check_document(doc).findings if f.kind == "monotonicity"]
    assert mono.severity == "warning"
    assert "mid-side" in mono.where and "far-side" in mono.where
    assert mono.numbers == {"kp_near": 0.18, "kp_far": 0.1, "threshold_m": 5.0}
    assert not [f for f in check_document(TABLE1).findings if f.kind == "monotonicity"]


def test_table1s_inferred_cells_are_reported() -> None:
    # SPEC §4: the derivative gains of the bottom row (e_l <= 3 m) were lost in the PDF's
    # text; kb/data/table1.json marks them. Read from the file, not from the document model.
    raw = json.loads(DEFAULT_PATH.read_text())
    marked = {r["name"]: r["inferred"] for row in raw["rules"] for r in row if r.get("inferred")}
    assert set(marked) == {"near-ahead", "near-side", "near-behind"}
    found = [f for f in check_document(TABLE1).findings if f.kind == "inferred"]
    assert {f.where.split()[1]: f for f in found}.keys() == marked.keys()
    for f in found:
        name = f.where.split()[1]
        assert f.severity == "info"
        assert set(f.numbers) == set(marked[name]) == {"angular.kd", "linear.kd"}


def test_warnings_never_refuse_a_document() -> None:
    # A document with an unstable cell is still a valid document.
    doc = with_gain(0, 0, "angular.kd", 100.0)
    assert kb.validate_document(doc.model_dump(mode="json")) == doc
    assert check_document(doc).findings[0].severity == "error"
