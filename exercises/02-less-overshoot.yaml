id: less-overshoot
title: Less overshoot on the rear case
text: |
  With smoothing (controller `expert-smooth`, the default), the UGV on the rear case crosses
  the UAV's track by about 0.25 m before it settles. Most of that run is spent in the
  near-ahead rule (row 0, column 0).

  Change only the near-ahead rule's angular gains so that the overshoot on the rear case is
  under 0.2 m and the largest angular jump at a rule switch stays under 0.05, without making
  ordinary following worse: the average deviation on two random flights must stay under
  0.15 m.
cases:
  - scenario: rear
    seeds: [0]
  - scenario: random
    seeds: [1, 2]
may_change:
  - rules[0][0].angular.*
goals:
  - metric: overshoot_m
    below: 0.2
    cases: [rear]
  - metric: max_switch_jump.angular
    below: 0.05
    cases: [rear]
  - metric: average_deviation_m
    below: 0.15
    cases: [random]
