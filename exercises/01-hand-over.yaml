id: hand-over
title: A hand-over without a jolt
text: |
  Without smoothing (controller `expert`), the angular command jumps by about 0.15 when the
  rear case switches from the near-ahead rule to the near-side rule and back: the two rules'
  angular gains are far apart.

  Change only the near-side rule's angular gains (row 0, column 1) so that the largest jump
  of the angular command at a rule switch stays under 0.05, while the overshoot stays under
  0.32 m. What does the near-side rule then have in common with the near-ahead rule?
cases:
  - scenario: rear
    seeds: [0]
    options: {controller: expert}
may_change:
  - rules[0][1].angular.*
goals:
  - metric: max_switch_jump.angular
    below: 0.05
  - metric: overshoot_m
    below: 0.32
