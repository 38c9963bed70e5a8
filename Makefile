# Fresh machine with Python >= 3.10 and pip:
#   make demo   set up, then run every available filter on the built-in synthetic default data
#   make test   set up, then run the test suite (what CI runs)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# The CPU build of torch: on these machines `pip install torch==2.13.0` takes a local CPU
# wheel. Elsewhere set TORCH_PIP="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"
# so that no multi-GB CUDA build is pulled in.
TORCH_PIP ?= torch==2.13.0
STAMP  := $(VENV)/.snowbench-installed

.PHONY: setup demo test bench lint clean system-deps

setup: $(STAMP)

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH_PIP)
	$(PY) -m pip install -q -e '.[torch,open3d,dask,dev]'
	$(PY) -m pip install -q --no-deps -e plugins/snowbench-outdet
	touch $(STAMP)

# Open3D (open3d-cpu) needs the system library libusb-1.0 on Debian/Ubuntu.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing libusb-1.0-0 (needed by open3d-cpu)"; \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null) || \
	  echo "WARNING: could not install libusb-1.0-0; the Open3D filters (ror, sor) will be listed as unavailable"; \
	else \
	  echo "WARNING: libusb-1.0 is missing; run: sudo apt-get install -y libusb-1.0-0 (else ror/sor are unavailable)"; \
	fi

demo: setup
	$(VENV)/bin/snowbench run

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/bench_classical.py

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info results/runs
