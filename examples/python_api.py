"""The lab from Python: the paper's rear case with the three controllers, a knowledge base
edited in code, and a batch of random flights. Run: .venv/bin/python examples/python_api.py"""

import kb
from sim import controllers, target
from sim.engine import Batch, Case, simulate

# The paper's Table 1, compiled for the simulation.
doc = kb.default_document()
table = doc.to_table()

# One simulation with its trace: the expert PID with cubic smoothing on the rear case.
result = simulate(Case(target.rear(), controllers.expert_smooth(table), duration_s=20.0))
print("expert-smooth on rear:", {k: round(v, 3) for k, v in result.metrics.to_dict().items()
                                 if isinstance(v, float)})  # fmt: skip
cols = result.trace.columns
rules = cols["rule"].astype(int)
changes = [k for k in range(1, len(rules)) if rules[k] != rules[k - 1]]
print("rule switches:", [(round(float(cols["t"][k]), 2), table.rule_names[rules[k]])
                         for k in changes])  # fmt: skip

# Edit one gain (near, target to the side: turn harder) and compare on the same scenario.
data = doc.model_dump(mode="json")
data["rules"][0][1]["angular"]["kp"] = 0.8
edited = kb.validate_document(data, "edited").to_table()
cases = [Case(target.rear(), controllers.expert(t)) for t in (table, edited)]
for name, m in zip(("Table 1", "edited"), Batch(cases).run(), strict=True):
    print(f"{name:8s} average deviation {m.average_deviation_m:.3f} m, time cost {m.time_cost_s} s")

# A batch: 500 seeded random flights, the traditional PID against the smoothed expert.
for ctl in (controllers.traditional_pid(), controllers.expert_smooth(table)):
    runs = Batch([Case(target.random_motion(s), ctl, seed=s, duration_s=60.0)
                  for s in range(500)]).run()  # fmt: skip
    mean = sum(m.average_deviation_m for m in runs) / len(runs)
    print(f"{ctl.name:14s} mean average deviation over 500 random flights: {mean:.3f} m")
