# spffo-jax: every entry point a user types. PY is the project's virtual environment.
PY ?= .venv/bin/python
TASK ?= synthetic
SEEDS ?= 3
OPTIONS ?= 4
EPOCHS ?= 300
OUT ?= runs
BENCH_ARGS ?=

.PHONY: install test train sweep bench clean

install:
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"

test:
	$(PY) -m pytest tests

# train writes a new timestamped run directory each time; sweep keeps one directory per
# (task, seeds) and passes --resume, so a killed sweep continues where it stopped.
# TASK=synthetic (the default) fits SPFFO on a generated switching-linear-system dataset with a
# hidden mode; any other TASK reads data/demos/$(TASK).npz.
DATA = $(if $(filter synthetic,$(TASK)),data/synthetic/switching.npz,data/demos/$(TASK).npz)

data/synthetic/switching.npz:
	$(PY) -m spffo_jax.synthetic --out $@

data/demos/%.npz:
	@echo "error: $@ does not exist: the demonstrations of the MuJoCo tasks are not made yet; TASK=synthetic works" >&2; exit 2

train: $(DATA)
	$(PY) -m spffo_jax.train --data $(DATA) --options $(OPTIONS) --seeds 0 \
	  --max-epochs $(EPOCHS) --out $(OUT)/$(TASK)/spffo/$$(date +%Y%m%d-%H%M%S)

sweep: $(DATA)
	$(PY) -m spffo_jax.train --data $(DATA) --options $(OPTIONS) \
	  --seeds $$(seq -s ' ' 0 $$(($(SEEDS)-1))) --max-epochs $(EPOCHS) --out $(OUT)/$(TASK)/spffo-sweep-$(SEEDS)seeds --resume

bench:
	$(PY) experiments/bench_inference.py --out results $(BENCH_ARGS)

clean:
	rm -rf runs .pytest_cache
