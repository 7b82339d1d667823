"""The ROS 2 side's speed figures (`scripts/bench-ros2`), each against a reference measured in the
same run:

- the node's control step (`Tracker.step`: the measured poses put into the engine's slot, one
  period advanced with its record, the Twist made) per period, against the engine's own
  per-period cost in a batch run of the same case (`simulate`), and as a share of the control
  period;
- reading a recorded flight from a ROS 2 bag (`read_flight`, which reads PoseStamped's position
  straight from its CDR bytes), against decoding the same messages with mcap-ros2-support's
  schema decoder, and against reading the CSV of the same samples.

Prints the figures; `--json` prints them as JSON. Nothing here is asserted: speed is reported.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import time
from typing import Any

import kb
from app.ros2.bags import BagWriter, read_flight
from app.ros2.tracker import PoseSample, Tracker
from sim.engine import simulate
from sim.scenarios import RunSpec, build_case
from sim.target import parse_trajectory_csv


def _best(fn: Any, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def control_step(periods: int, repeat: int) -> dict[str, float]:
    spec = RunSpec()
    table = kb.default_document().to_table()
    trace = simulate(build_case(spec, table)).trace.columns
    n = min(periods, len(trace["t"]))
    ugv = [PoseSample(float(trace["x"][k]), float(trace["y"][k]), float(trace["yaw"][k]))
           for k in range(n)]  # fmt: skip
    uav = [PoseSample(float(trace["target_x"][k]), float(trace["target_y"][k])) for k in range(n)]
    tracker = Tracker(spec, table)

    def node() -> None:
        tracker.pool.reset(tracker.slot)
        for k in range(n):
            tracker.step(ugv[k], uav[k])

    case = build_case(spec, table)
    node_s = _best(node, repeat) / n
    batch_s = _best(lambda: simulate(case), repeat) / len(trace["t"])
    return {"periods": n, "node_step_us": node_s * 1e6, "engine_period_us": batch_s * 1e6,
            "ratio": node_s / batch_s, "share_of_period": node_s / spec.dt_s}  # fmt: skip


def bag_reading(messages: int, repeat: int) -> dict[str, float]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    buf = io.BytesIO()
    w = BagWriter(buf)
    rows = ["t,x,y,z"]
    for k in range(messages):
        t = k * 0.01
        x, y = math.cos(t), math.sin(t)
        w.pose("/uav/pose", round(t * 1e9), x, y, 1.0, 0.0)
        rows.append(f"{t!r},{x!r},{y!r},1.0")
    w.finish()
    data, text = buf.getvalue(), "\n".join(rows) + "\n"

    def decoder() -> None:
        reader = make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory()])
        for _s, _c, _m, msg in reader.iter_decoded_messages(["/uav/pose"]):
            _ = msg.pose.position.x

    fast_s = _best(lambda: read_flight(data, "bench.mcap"), repeat)
    decoder_s = _best(decoder, repeat)
    csv_s = _best(lambda: parse_trajectory_csv(text, "bench.csv"), repeat)
    return {"messages": messages, "bag_mb": len(data) / 1e6,
            "read_flight_msg_per_s": messages / fast_s, "decoder_msg_per_s": messages / decoder_s,
            "csv_rows_per_s": messages / csv_s, "vs_decoder": decoder_s / fast_s,
            "vs_csv": csv_s / fast_s}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench-ros2", description=__doc__.splitlines()[0])
    p.add_argument("--periods", type=int, default=1000, help="control periods (default 1000)")
    p.add_argument("--messages", type=int, default=100_000, help="bag messages (default 1e5)")
    p.add_argument("--repeat", type=int, default=3, help="best of N (default 3)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    figures = {"control_step": control_step(a.periods, a.repeat),
               "bag_reading": bag_reading(a.messages, a.repeat)}  # fmt: skip
    if a.json:
        print(json.dumps(figures, indent=2))
        return 0
    c, b = figures["control_step"], figures["bag_reading"]
    print(f"control step: {c['node_step_us']:.1f} us per period on measured poses "
          f"({c['periods']:.0f} periods), {c['ratio']:.1f}x the engine's batch period "
          f"({c['engine_period_us']:.2f} us); {100 * c['share_of_period']:.2f} % of the "
          "20 ms control period")  # fmt: skip
    print(f"bag reading: {b['read_flight_msg_per_s']:.3g} PoseStamped/s ({b['messages']:.0f} "
          f"messages, {b['bag_mb']:.1f} MB), {b['vs_decoder']:.1f}x the schema decoder "
          f"({b['decoder_msg_per_s']:.3g}/s), {b['vs_csv']:.1f}x the CSV of the same samples "
          f"({b['csv_rows_per_s']:.3g} rows/s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
