# The two commands of README.md: `make run` and `make test`. Both install into .venv first.
VENV ?= .venv
PY := $(VENV)/bin/python
# The ROS 2 extra is installed too: its tests (real rclpy over Fast DDS) are in the suite.
EXTRAS ?= dev,ros

.PHONY: run test test-fast lint bench
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[$(EXTRAS)]'
	touch $@

run: $(VENV)/.installed
	$(VENV)/bin/expertpid serve

# Two passes: the tests not marked serial spread over TEST_WORKERS processes (pytest-xdist),
# then the serial ones (they measure time on a real server) alone. pytest exits 5 when it
# collects no test: that is a failure of the suite, reported as such.
# Both passes run whatever the first gave; the target fails if either did. Each prints its 15
# slowest phases (the suite's time is watched: README).
TEST_WORKERS ?= 2
test: $(VENV)/.installed
	@rc=0; $(PY) -m pytest -n $(TEST_WORKERS) --dist worksteal -m "not serial" --durations=15 || rc=$$?; \
	$(PY) -m pytest -m serial --durations=15 || rc=$$?; exit $$rc

# The everyday subset: everything not marked slow (browsers, servers in processes, the
# live sockets' timers, Docker, the fuzzer), stopping at the first failure. Not what CI runs.
test-fast: $(VENV)/.installed
	$(PY) -m pytest -m "not slow" -x -q

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

bench: $(VENV)/.installed
	$(VENV)/bin/expertpid bench
