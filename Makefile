# spffo-jax: every entry point a user types. PY is the project's virtual environment.
PY ?= .venv/bin/python
TASK ?= synthetic
SEEDS ?= 3
OPTIONS ?= 4
EPOCHS ?= $(if $(filter synthetic,$(TASK)),300,3000)
# RUNS, not OUT: a variable of the environment named OUT (as on the GPU machine) would win over ?=
RUNS ?= runs
BENCH_ARGS ?=
METHOD ?= spffo
METHODS ?= spffo
ARGS ?=
# Run directories of K other than 4 get a suffix: runs/<task>/spffo-k8/...
KSUF = $(if $(filter 4,$(OPTIONS)),,-k$(OPTIONS))
ALL_METHODS ?= spffo,spffo_plain,bc,pffo,hips,iswbc,dvl,option_gail
ABLATION_K ?= 1 2 8
SWEEP_SEEDS ?= 5

.PHONY: install test test-all train sweep sweep-all table bench bench-envs demos clean

install:
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"

test:
	$(PY) -m pytest tests -m "not slow"

test-all:
	$(PY) -m pytest tests

# train writes a new timestamped run directory each time; sweep keeps one directory per
# (task, seeds) and passes --resume, so a killed sweep continues where it stopped.
# TASK=synthetic (the default) fits SPFFO on a generated switching-linear-system dataset with a
# hidden mode; any other TASK reads data/demos/$(TASK).npz.
DATA = $(if $(filter synthetic,$(TASK)),data/synthetic/switching.npz,data/demos/$(TASK).npz)

data/synthetic/switching.npz:
	$(PY) -m spffo_jax.synthetic --out $@

data/demos/%.npz:
	@echo "error: $@ does not exist: make it with 'make demos TASKS=$*' (needs data/experts/$*.msgpack, except the biped); TASK=synthetic works" >&2; exit 2

# TASK=<one of the nine> also evaluates the learned policy in the MJX env (spffo_jax.experiment).
train: $(DATA)
ifeq ($(TASK),synthetic)
	$(PY) -m spffo_jax.train --data $(DATA) --options $(OPTIONS) --seeds 0 \
	  --max-epochs $(EPOCHS) --out $(RUNS)/$(TASK)/spffo/$$(date +%Y%m%d-%H%M%S)
else
	$(PY) -m spffo_jax.experiment --task $(TASK) --method $(METHOD) --data $(DATA) --options $(OPTIONS) --seeds 0 \
	  --max-epochs $(EPOCHS) --out $(RUNS)/$(TASK)/$(METHOD)/$$(date +%Y%m%d-%H%M%S)
endif

sweep: $(DATA)
ifeq ($(TASK),synthetic)
	$(PY) -m spffo_jax.train --data $(DATA) --options $(OPTIONS) \
	  --seeds $$(seq -s ' ' 0 $$(($(SEEDS)-1))) --max-epochs $(EPOCHS) --out $(RUNS)/$(TASK)/spffo-sweep-$(SEEDS)seeds --resume
else
	for m in $$(echo $(METHODS) | tr ',' ' '); do \
	  case $$m in spffo*|pffo|option_gail) suf=$(KSUF);; *) suf=;; esac; d=$(RUNS)/$(TASK)/$$m$$suf/sweep-$(SEEDS)seeds; \
	  if [ -f $$d/summary.json ]; then echo "$$d: done, skipped"; continue; fi; \
	  $(PY) -m spffo_jax.experiment --task $(TASK) --method $$m --data $(DATA) --options $(OPTIONS) \
	    --seeds $$(seq -s ' ' 0 $$(($(SEEDS)-1))) --max-epochs $(EPOCHS) --out $$d \
	    $$(case $$m in spffo*) echo --resume;; esac) $(ARGS) || exit 1; done
endif

# Every task that has demos x every method x SWEEP_SEEDS (default 5), plus SPFFO with K in ABLATION_K:
# for the GPU. Resumable: finished runs are skipped, SPFFO runs continue from their checkpoints.
# ISW-BC and DVL run where data/demos/<task>_supp.npz exists (experiments/make_supplementary.py).
sweep-all:
	for t in $$(ls data/demos/*.npz | xargs -n1 basename | sed 's/\.npz$$//' | grep -v -e _markov -e _supp); do \
	  ms=$(ALL_METHODS); [ -f data/demos/$${t}_supp.npz ] || ms=$$(echo $$ms | tr ',' '\n' | grep -v -e iswbc -e dvl | paste -sd,); \
	  $(MAKE) sweep TASK=$$t SEEDS=$(SWEEP_SEEDS) METHODS=$$ms ARGS="$(ARGS)" || exit 1; \
	  for k in $(ABLATION_K); do $(MAKE) sweep TASK=$$t SEEDS=$(SWEEP_SEEDS) METHODS=spffo OPTIONS=$$k ARGS="$(ARGS)" || exit 1; done; \
	done

# results/table2.{md,csv}, biped.md and the figures (fig2, fig3, fig4, fig_options_*) from every runs/<task>/<method>/*/summary.json
table:
	$(PY) experiments/make_table.py --runs $(RUNS) --out results

bench:
	$(PY) experiments/bench_inference.py --out results $(BENCH_ARGS)

# Env steps/s of the nine tasks: 16 envs on CPU, 1024 and 4096 on a GPU (results/bench_envs_<cpu,gpu>.md).
bench-envs:
	$(PY) experiments/bench_envs.py --out results $(BENCH_ARGS)

# Demonstrations from the saved experts (TASKS= a subset; default the biped and every task with an expert).
TASKS ?=
demos:
	$(PY) experiments/make_demos.py $(if $(TASKS),--tasks $(TASKS))

clean:
	rm -rf runs .pytest_cache
