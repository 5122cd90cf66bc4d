# Two commands set everything up on a fresh machine: `make demo` and `make test`.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.skd_ros-installed
DEMO   ?= build/demo

.PHONY: venv test lint demo clean

venv: $(STAMP)
	@bash scripts/ensure_libusb.sh

$(STAMP): requirements.txt setup.py setup.cfg
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps -e .
	@touch $(STAMP)

test: venv
	$(PY) -m pytest test

lint: venv
	$(VENV)/bin/ruff check skd_ros test
	$(VENV)/bin/ruff format --check skd_ros test

demo: venv
	bash scripts/demo.sh $(PY) $(DEMO)

clean:
	rm -rf build .pytest_cache
