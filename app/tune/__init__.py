"""Knowledge-base acquisition: tune a rule table's gains (and thresholds), or the fixed-gain
PID, from experiments with CMA-ES.

- `objective`: the terms (the paper's four metrics, the jumps) and their weights;
- `search`: the search, one `sim.engine.evaluate_gains` call a generation;
- `cluster`: the same on a Dask cluster; `jobs`: searches in worker threads (REST);
- `output`: the result as a document with its provenance; `report`: Markdown and plots;
- `command`: `expertpid tune`; `bench`: the speed figures (`scripts/bench-tune`).
"""
