PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: run test test-slow lint bench bench-record bench-vision claims proto clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/pip install -q -e .
	touch $@

$(TEST_STAMP): pyproject.toml tests/js/package-lock.json | $(BIN)/python
	$(BIN)/pip install -q -e '.[test]'
	# the Foxglove WebSocket client the live-view test runs (npm @foxglove/ws-protocol); skipped without node
	if command -v npm >/dev/null; then npm ci --prefix tests/js --no-audit --no-fund --loglevel=error; fi
	touch $@ $(STAMP)

run: $(STAMP)
	$(BIN)/mavswarm run $(ARGS)

test: $(TEST_STAMP)
	$(BIN)/python -m pytest -q -m "not slow" --durations=15 $(PYTEST_ARGS)

lint: $(TEST_STAMP)
	$(BIN)/ruff check .

test-slow: $(TEST_STAMP)
	$(BIN)/python -m pytest -q -m slow $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python bench/lockstep_rtf.py
	# 200 agents: completes with none lost (one 10 s run, ~2 min on 2 cores)
	$(BIN)/python bench/lockstep_rtf.py --agents 200 --repeat 1 --duration 10 --floor-agents 0
	$(BIN)/python bench/vehicle_bridge.py
	$(BIN)/python bench/security_cost.py
	$(BIN)/python bench/world_scaling.py
	$(BIN)/python bench/realtime_latency.py

bench-vision: $(STAMP)
	$(BIN)/python bench/vision.py

bench-record: $(STAMP)
	$(BIN)/python bench/recorder_throughput.py

claims: $(STAMP)
	$(BIN)/python bench/claims.py $(ARGS)

proto: $(TEST_STAMP)
	$(BIN)/python -m grpc_tools.protoc -I wire/proto --python_out=wire/gen --pyi_out=wire/gen wire/proto/mavswarm/v1/messages.proto

clean:
	rm -rf $(VENV) build *.egg-info
