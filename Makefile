.PHONY: setup test demo lint bench clean

VENV := .venv
PY := $(VENV)/bin/python
# pytest-xdist workers for `make test` (tests/conftest.py groups the tests; 0 runs them in this process).
TEST_WORKERS ?= 2

setup:
	bash .ci/setup.sh

test: setup
	$(VENV)/bin/ruff check contactart_data tests benchmarks tools docs
	$(PY) -m pytest -q -ra --durations=25 -n $(TEST_WORKERS) --dist loadgroup

demo: setup
	bash .ci/demo.sh

lint: setup
	$(VENV)/bin/ruff check contactart_data tests benchmarks tools docs

bench: setup
	$(PY) benchmarks/store_bench.py

clean:
	rm -rf $(VENV) .pytest_cache
