# The two README commands: `make demo` (the main job) and `make test` (the test suite).
# Both bootstrap .venv/ (pinned requirements.txt) when it is absent or stale.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export TORCHINDUCTOR_CACHE_DIR ?= $(CURDIR)/.cache/inductor
export TORCH_HOME ?= $(CURDIR)/.cache/torch
export PYTHONUNBUFFERED := 1
# The official R2D2 weights beside a development checkout (../shared/data): development and CI runs
# use them and never download; elsewhere they are fetched into ~/.cache/icdc_ros/ on first use.
SHARED_R2D2_WEIGHTS := $(abspath $(CURDIR)/../shared/data/r2d2/r2d2_WASF_N16.pt)
ifeq ($(origin ICDC_R2D2_WEIGHTS),undefined)
ifneq ($(wildcard $(SHARED_R2D2_WEIGHTS)),)
export ICDC_R2D2_WEIGHTS := $(SHARED_R2D2_WEIGHTS)
endif
endif

.PHONY: demo test venv sample sample-nerf bench clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# make demo VIEW=1: the Foxglove live view on ws://127.0.0.1:8765 while the online graph runs (docs/live_view.md)
demo: $(STAMP)
	$(PY) launch_scripts/main_job.py --bags bags --runs runs $(if $(VIEW),--view) $(ARGS)

test: $(STAMP)
	$(PY) -m pytest -q --timeout=600 --durations=15 test

# Regenerate the committed sample in bags/ (see README): `make sample` writes the bags only; `make sample-nerf`
# trains the NeRF blocks of the training places P1, P2 (--steps per block: the same blocks whatever the load;
# abandoned blocks are retried). SAMPLE_PRESET=sample_next: the calibrated stereo sample (bench/RESULTS_sample.md,
# png camera images: the bags' budget), whose blocks train with stereo depth and the two-view check.
SAMPLE_PRESET ?= sample_next
SAMPLE_COMPRESSED := $(if $(filter sample,$(SAMPLE_PRESET)),,--compressed png)
NERF_STEPS ?= 1600
NERF_CONFIG ?= config/nerf_sample.json
sample: $(STAMP)
	rm -rf .cache/sample && $(VENV)/bin/icdc synth --preset $(SAMPLE_PRESET) --seed 0 --out .cache/sample $(SAMPLE_COMPRESSED)
	rm -rf bags && mkdir -p bags && cp -r .cache/sample/bags/* bags/

sample-nerf: $(STAMP)
	for p in P1 P2; do $(VENV)/bin/icdc refine-map --bags bags/$$p/* --out .cache/sample_maps/$$p --overwrite \
	  || exit 1; done
	for p in P1 P2; do ICDC_TORCH_THREADS=1 $(VENV)/bin/icdc train-nerf --bags bags/$$p/* --map .cache/sample_maps/$$p \
	  --out bags/nerf/$$p --steps $(NERF_STEPS) --holdout-every 10 --config $(NERF_CONFIG) --overwrite \
	  --retry-abandoned & done; wait

# Benchmarks (figures in the README). The R2D2 one compares against a checkout of naver/r2d2
# outside this tree: make bench R2D2_OFFICIAL=/tmp/r2d2_official
bench: $(STAMP)
	for b in bench/bench_*.py; do \
	  case $$b in *bench_r2d2.py) [ -n "$(R2D2_OFFICIAL)" ] && $(PY) $$b --official $(R2D2_OFFICIAL) || true;; \
	  *) $(PY) $$b || exit 1;; esac; done

clean:
	rm -rf runs build install log .pytest_cache
