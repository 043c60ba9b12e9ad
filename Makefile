# oaworkstation: `make run` starts the workstation on the simulated pool,
# `make test` runs the whole suite headless. Both install what is missing first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: run test lint test-slow bench install sysdeps screenshot clean

install: $(STAMP)

sysdeps:
	@bash scripts/sysdeps.sh

$(STAMP): pyproject.toml constraints.txt scripts/sysdeps.sh
	@bash scripts/sysdeps.sh
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[test]'
	@touch $(STAMP)

run: install
	@bash scripts/sysdeps.sh
	$(VENV)/bin/oaw

# Two passes: everything not measured against the wall clock on TEST_WORKERS processes (a module
# stays on one worker, so its module fixtures are built once), then the realtime tests alone.
TEST_WORKERS ?= 2

test: install lint
	@bash scripts/sysdeps.sh
	QT_QPA_PLATFORM=offscreen $(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadfile -m "not realtime"
	QT_QPA_PLATFORM=offscreen $(PY) -m pytest -q -p no:cacheprovider -m realtime

# The layering contract (import-linter), style and imports (ruff), types of the Qt-free packages (mypy).
lint: install
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check oaworkstation tests benchmarks scripts
	$(VENV)/bin/mypy

test-slow: install
	QT_QPA_PLATFORM=offscreen OAW_SLOW=1 $(PY) -m pytest -q -p no:cacheprovider -m slow

bench: install
	@for b in benchmarks/bench_*.py; do echo "== $$b"; QT_QPA_PLATFORM=offscreen $(PY) $$b || exit 1; done

screenshot: install
	xvfb-run -a -s "-screen 0 1600x1000x24" $(VENV)/bin/oaw --screenshot docs/images/workstation.png --quit-after 12

clean:
	rm -rf $(VENV) build *.egg-info
