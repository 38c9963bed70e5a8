# Fresh machine with CPython 3.11 and pip (the lock's target; see requirements/lock.txt):
#   make demo   set up from the lock, then run every available filter on the built-in synthetic default data
#   make test   set up from the lock, then run the test suite (what CI runs, with make test-isa)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
LOCK   ?= requirements/lock.txt
PIP_VERSION ?= 26.3.1
# torch's CPU build (torch==2.13.0+cpu in the lock) is on PyTorch's own index, not on PyPI. These
# machines have the wheel in pip's find-links folder, so nothing is needed; elsewhere run
#   make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_INDEX ?=
TORCH_INDEX_FLAG := $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX))
STAMP  := $(VENV)/.snowbench-installed
# The extras the set-up installs and the lock covers.
EXTRAS := torch,open3d,dask,optuna,onnx,openvino,dev

.PHONY: setup demo test test-fast test-isa test-latest bench lint lock clean system-deps

setup: $(STAMP)

# Every third-party version comes from the lock; the package itself is installed without
# dependencies and without build isolation, so its build backend is the locked one too.
$(STAMP): pyproject.toml plugins/snowbench-outdet/pyproject.toml $(LOCK)
	@$(MAKE) --no-print-directory system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -c 'import sys; v = "%d.%d" % sys.version_info[:2]; v == "3.11" or print(f"WARNING: the lock is for CPython 3.11, this is {v}; if an install fails, run make lock")'
	$(PY) -m pip install -q pip==$(PIP_VERSION)
	$(PY) -m pip install -q $(TORCH_INDEX_FLAG) -r $(LOCK) || { \
	  echo "make setup: installing $(LOCK) failed; if torch==2.13.0+cpu was not found, run: make setup TORCH_INDEX=https://download.pytorch.org/whl/cpu"; exit 1; }
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	$(PY) -m pip install -q --no-deps --no-build-isolation -e plugins/snowbench-outdet
	$(PY) -m pip check
	$(PY) tools/warm_numba.py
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

# Test processes (pytest-xdist): one per usable core, at most 4 (each loads torch and the data).
TEST_JOBS ?= $(shell $(PYTHON) -c 'import os; print(min(4, len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else 2)')
PYTEST := $(PY) -m pytest -q -n $(TEST_JOBS) --dist loadgroup

test: setup
	$(PYTEST)

# The inner loop: no test marked slow, none that reads the real scans.
test-fast: setup
	$(PYTEST) -m "not slow and not data"

# Tests whose results depend on the CPU's kernels (marker `kernels`), once with the portable
# kernels and once capped at AVX2, so an AVX-512 machine sees what an AVX2-only one computes.
# ATEN_CPU_CAPABILITY caps torch's own kernels, ONEDNN_MAX_CPU_ISA its oneDNN convolutions.
# On a CPU with nothing above AVX2 (no avx512f, avx_vnni or amx_tile in /proc/cpuinfo) the
# capped pass would repeat `make test`, which ran these tests on that CPU's AVX2 kernels: it is
# skipped there, with a line saying so (ISA_AVX2_PASS=1 runs it anyway).
test-isa: setup
	ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=SSE41 $(PYTEST) -m kernels
	@if [ "$(ISA_AVX2_PASS)" = 1 ] || [ ! -r /proc/cpuinfo ] || grep -qwE 'avx512f|avx_vnni|amx_tile' /proc/cpuinfo; then \
		echo "ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 $(PYTEST) -m kernels"; \
		ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 $(PYTEST) -m kernels; \
	else \
		echo "make test-isa: AVX2 pass skipped: this CPU has nothing above AVX2 (no avx512f, avx_vnni or amx_tile in /proc/cpuinfo), so make test ran these tests on its AVX2 kernels; ISA_AVX2_PASS=1 runs it anyway"; \
	fi

# The suite against the newest releases that pyproject's ranges allow, in a separate venv:
# drift of a dependency shows up here on purpose, not in `make test` by accident.
LATEST_VENV ?= .venv-latest
test-latest:
	rm -rf $(LATEST_VENV)
	$(PYTHON) -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/python -m pip install -q --upgrade pip setuptools wheel
	$(LATEST_VENV)/bin/python -m pip install -q $(TORCH_INDEX_FLAG) "$$(grep -E '^torch==' $(LOCK))"
	$(LATEST_VENV)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -e '.[$(EXTRAS)]'
	$(LATEST_VENV)/bin/python -m pip install -q --upgrade --upgrade-strategy eager -e plugins/snowbench-outdet
	$(LATEST_VENV)/bin/python -m pip list --format=freeze > $(LATEST_VENV)/versions.txt
	SNOWBENCH_UNLOCKED=1 $(LATEST_VENV)/bin/python -m pytest -q -n $(TEST_JOBS) --dist loadgroup

# Regenerate the lock from pyproject's ranges (newest versions they allow) for CPython 3.11 on
# x86-64 Linux with glibc >= 2.35, torch's CPU build included. Review the diff, then `make test`.
LOCK_TORCH_SOURCE ?= $(if $(wildcard /opt/wheels/torch-2.13.0+cpu-*.whl),--find-links /opt/wheels,--extra-index-url https://download.pytorch.org/whl/cpu --index-strategy unsafe-best-match)
lock:
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q "$$(grep -E '^uv==' $(LOCK) || echo uv)"
	$(VENV)/bin/uv pip compile pyproject.toml requirements/tools.in $(addprefix --extra ,$(subst $(comma), ,$(EXTRAS))) \
	  --python-version 3.11 --python-platform x86_64-manylinux_2_35 --override requirements/torch-cpu.txt \
	  $(LOCK_TORCH_SOURCE) --custom-compile-command "make lock" -o $(LOCK)
comma := ,

bench: setup
	$(PY) benchmarks/bench_classical.py

lint: setup
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) $(LATEST_VENV) build *.egg-info results/runs
