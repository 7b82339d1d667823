"""From the lab to the robot: the knowledge base a person tuned in the lab, run on a real UGV
as a ROS 2 node, with the UAV's pose from ROS 2 or MAVLink, and ROS 2 bags in and out.

- `frames`: frames and units (quaternions, NED, Twist from the controller's commands).
- `tracker`: the control step (one engine Pool slot fed the measured poses) and its safety
  rules (stale, missing and non-finite poses give a zero Twist).
- `params`: the node's parameters (one table: names, defaults, checks) and the ROS 2 parameter
  file `expertpid export --format ros2-params` writes.
- `library`: the knowledge base from a file, a parameter file or a lab server (`--follow`).
- `bags`, `msgdefs`: ROS 2 bags (MCAP) in (a recorded flight) and out (recordings, run logs).
- `mavlink`: the UAV's position from a MAVLink stream (pymavlink).
- `node`: the rclpy node `expertpid_tracker`; `cli`: `expertpid ros2` and `expertpid export`.

Only `node` and `mavlink` import rclpy or pymavlink, the `ros` extra; the rest runs without it.
"""

EXTRA_HINT = (
    "it needs the ROS 2 extra: pip install 'expertpid-lab[ros]' "
    "(in a checkout: pip install -e '.[dev,ros]')"
)
