"""`expertpid sweep`: does the paper's direction hold, and over which range of the command
scale and of the vehicle's speed limit? `app.runs.sweep` runs the three controllers at every
grid point in one batch (the whole grid costs about one second); this module judges a grid
point and prints the grid.

The direction, per grid point, is the paper's claim for the rear case: expert-smooth lower than
the traditional PID on average deviation, overshoot and time cost, not higher on steady-state
deviation, and with smoothing a max_control_jump at most half the unsmoothed expert's.
"""

from __future__ import annotations

from typing import Any

CHECKS = ("average_deviation", "overshoot", "time_cost", "steady_state", "jump_halved")
DEFAULT_SCALES = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0)
"""`expertpid sweep --scales` and POST /api/sweep's `scales` when not given."""
DEFAULT_SPEEDS = (0.4, 0.6, 0.8, 1.0)
"""`expertpid sweep --speeds` [m/s] and POST /api/sweep's `speeds` when not given."""


def direction(m: dict[str, dict[str, Any]]) -> dict[str, bool]:
    pid, exp, smo = m["pid"], m["expert"], m["expert-smooth"]
    tc_s, tc_p = smo["time_cost_s"], pid["time_cost_s"]
    return {
        "average_deviation": smo["average_deviation_m"] < pid["average_deviation_m"],
        "overshoot": smo["overshoot_m"] < pid["overshoot_m"],
        "time_cost": tc_s is not None and (tc_p is None or tc_s < tc_p),
        "steady_state": (smo["steady_state_deviation_m"] or 0.0)
        <= (pid["steady_state_deviation_m"] or 0.0),
        "jump_halved": all(
            smo["max_control_jump"][ch] <= 0.5 * exp["max_control_jump"][ch]
            for ch in ("linear", "angular")
        ),
    }


def format_sweep(rows: list[dict[str, Any]]) -> str:
    head = f"{'scale':>6} {'v_max':>6}  " + " ".join(f"{c:>17}" for c in CHECKS)
    lines = [head]
    for r in rows:
        marks = " ".join(f"{'yes' if r['holds'][c] else 'no':>17}" for c in CHECKS)
        lines.append(f"{r['command_scale']:>6g} {r['speed_max_m_s']:>6g}  {marks}")
    return "\n".join(lines)
