# SPDX-License-Identifier: Apache-2.0
# `make test` and `make demo` do all set-up themselves (scripts/bootstrap.sh) on a fresh Debian.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
BUILD ?= build
ASAN_BUILD ?= build-asan
JOBS ?= $(shell nproc)
CMAKE := $(VENV)/bin/cmake
DEVPATH := PYTHONPATH=$(CURDIR)/python:$(CURDIR)/$(BUILD)/python

.PHONY: setup build asan wheel lint format stubs test test-python demo bench clean

setup:
	@bash scripts/bootstrap.sh

build: setup
	@$(CMAKE) -S . -B $(BUILD) -G Ninja -DCMAKE_BUILD_TYPE=Release -DPython_EXECUTABLE=$(CURDIR)/$(PY) \
	  -DKSE_PYTEST=ON -DKSE_WITH_TORCH=ON > $(BUILD).configure.log || (cat $(BUILD).configure.log; exit 1)
	@$(CMAKE) --build $(BUILD) -j $(JOBS)

asan: setup
	@$(CMAKE) -S . -B $(ASAN_BUILD) -G Ninja -DCMAKE_BUILD_TYPE=Debug -DKSE_SANITIZE=ON \
	  -DKSE_BUILD_PYTHON=OFF -DKSE_BUILD_APPS=OFF > $(ASAN_BUILD).configure.log || (cat $(ASAN_BUILD).configure.log; exit 1)
	@$(CMAKE) --build $(ASAN_BUILD) -j $(JOBS)
	cd $(ASAN_BUILD) && UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 $(CURDIR)/$(VENV)/bin/ctest --output-on-failure -j $(JOBS)

# The wheel users get: kse._core without libtorch and without headers, installed into the venv.
wheel: setup
	@$(PY) -m pip install -q --no-build-isolation --no-deps . && $(PY) scripts/check_wheel.py

lint: setup
	$(VENV)/bin/ruff check python tests/python bench scripts
	$(VENV)/bin/ruff format --check python tests/python bench scripts
	$(VENV)/bin/mypy
	clang-format --dry-run -Werror $$(git ls-files 'cpp/*.h' 'cpp/*.cc' 'tests/*.cc' 'apps/*.cc')

format: setup
	$(VENV)/bin/ruff format python tests/python bench scripts
	$(VENV)/bin/ruff check --fix python tests/python bench scripts
	clang-format -i $$(git ls-files 'cpp/*.h' 'cpp/*.cc' 'tests/*.cc' 'apps/*.cc')

# python/kse/_core.pyi from the built kse._core (pybind11-stubgen + scripts/gen_stubs_overlay.pyi);
# tests/python/test_stubs.py fails until the checked-in stub is what this writes.
stubs: build
	$(PY) scripts/gen_stubs.py --build-dir $(BUILD)

# gtest + consumer project + pytest (build-tree extension, BLAS/OpenMP threads as the machine
# sets them) in ctest; the Python tests again at one BLAS/OpenMP thread (a thread-dependent
# result cannot pass on one machine and fail on the next; PYTEST_ONCE: the slow end-to-end
# tests whose results are thread-independent by construction run once, in ctest); then the
# sanitizer build. Every part runs even when an earlier one failed; the last line names each
# part that failed.
PYTEST_ONCE ?= not once_per_make_test
test: build wheel lint
	@failed=""; \
	( cd $(BUILD) && $(CURDIR)/$(VENV)/bin/ctest --output-on-failure -j $(JOBS) ) || failed="$$failed ctest"; \
	echo "== pytest at OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1"; \
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 KSE_BUILD_DIR=$(CURDIR)/$(BUILD) $(DEVPATH) $(PY) -m pytest -q tests/python \
	  -p no:cacheprovider -m "$(PYTEST_ONCE)" || failed="$$failed pytest-1-thread"; \
	$(MAKE) --no-print-directory asan || failed="$$failed asan"; \
	if [ -n "$$failed" ]; then echo "make test: FAILED:$$failed"; exit 1; fi; \
	echo "make test: ctest, pytest at one thread and the sanitizer build passed"

test-python: build
	$(DEVPATH) $(PY) -m pytest -q tests/python $(PYTEST_ARGS)

demo: wheel
	$(VENV)/bin/kse demo $(DEMO_ARGS)

bench: build
	$(DEVPATH) $(PY) bench/run.py $(BENCH_ARGS)

clean:
	rm -rf $(BUILD) $(ASAN_BUILD) build/wheel dist *.configure.log
