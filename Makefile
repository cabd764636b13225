# Set-up and the main commands. `make demo` and `make test` each create the environment first.
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build that lies on disk here; on a GPU machine use e.g.
#   make setup TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
TORCH ?= torch==2.13.0
OUT ?= out

.PHONY: setup demo test bench clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[test,lerobot]'
	$(PY) -m pip install -q --no-deps lerobot==0.4.4
	touch $@

# The built-in objects' source demonstrations, recorded once into the cache (about a minute).
$(VENV)/.demos: $(VENV)/.installed
	$(VENV)/bin/slipdiff demo --all
	touch $@

setup: $(VENV)/.demos

demo: setup
	$(VENV)/bin/slipdiff generate --out $(OUT)

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/fit.py

clean:
	rm -rf $(VENV) $(OUT)
