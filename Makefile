# spffo-jax: every entry point a user types (`make help` lists them). PY is the project's virtual
# environment; SPFFO the `spffo` command (as a module, so it also works where the package is on
# PYTHONPATH rather than installed, as on the GPU machine).
PY ?= .venv/bin/python
SPFFO ?= $(PY) -m spffo_jax.cli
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
SWEEP_SEEDS ?= 5
TASKS ?=

.DEFAULT_GOAL := help
.PHONY: help install test test-all train sweep sweep-all table readme-table docs bench bench-envs bench-recovery demos draws variants stages stages-draws stages-hard clean

help: ## this list
	@echo "spffo-jax: make <target> [VAR=value ...]"
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/' | awk -F'\t' '{printf "  %-15s %s\n", $$1, $$2}'
	@echo "Variables: TASK=$(TASK) METHOD=$(METHOD) METHODS=$(METHODS) SEEDS=$(SEEDS) OPTIONS=$(OPTIONS) EPOCHS=$(EPOCHS) RUNS=$(RUNS) ARGS='$(ARGS)'"

install: ## create .venv and install the package with its pinned dependencies (and the test and docs extras)
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test,docs]"

# Two workers, each test module on one (its module-scoped compiled functions are shared
# there): XLA compiles on one thread, so two halve the wall time on 2 cores.
TEST_WORKERS ?= 2
test: ## the fast test suite (CPU, tiny problems; what CI runs)
	$(PY) -m pytest tests -m "not slow" -n $(TEST_WORKERS) --dist loadfile

test-all: ## every test, the slow end-to-end MJX runs included
	$(PY) -m pytest tests -n $(TEST_WORKERS) --dist loadfile

# TASK=synthetic (the default) fits SPFFO on a generated switching-linear-system dataset with a
# hidden mode; any other TASK reads data/demos/$(TASK).npz and evaluates in the MJX env (a task
# or demos that do not exist get an error from the command that says what to do).
DATA = $(if $(filter synthetic,$(TASK)),data/synthetic/switching.npz,data/demos/$(TASK).npz)

data/synthetic/switching.npz:
	$(PY) -m spffo_jax.data.synthetic --out $@

train: $(if $(filter synthetic,$(TASK)),$(DATA)) ## fit one seed: SPFFO on the synthetic task by default; TASK=<task> [METHOD=bc] evaluates in MJX
ifeq ($(TASK),synthetic)
	$(SPFFO) train --data $(DATA) --options $(OPTIONS) --seeds 0 \
	  --max-epochs $(EPOCHS) --out $(RUNS)/$(TASK)/spffo/$$(date +%Y%m%d-%H%M%S) $(ARGS)
else
	$(SPFFO) experiment --task $(TASK) --method $(METHOD) --data $(DATA) --options $(OPTIONS) --seeds 0 \
	  --max-epochs $(EPOCHS) --out $(RUNS)/$(TASK)/$(METHOD)/$$(date +%Y%m%d-%H%M%S) $(ARGS)
endif

sweep: $(if $(filter synthetic,$(TASK)),$(DATA)) ## seeds 0..SEEDS-1 of each of METHODS on TASK, one program per method; resumable
ifeq ($(TASK),synthetic)
	$(SPFFO) train --data $(DATA) --options $(OPTIONS) \
	  --seeds $$(seq -s ' ' 0 $$(($(SEEDS)-1))) --max-epochs $(EPOCHS) --out $(RUNS)/$(TASK)/spffo-sweep-$(SEEDS)seeds --resume
else
	$(SPFFO) sweep --task $(TASK) --methods $(METHODS) --seeds $(SEEDS) --options $(OPTIONS) --max-epochs $(EPOCHS) \
	  --runs $(RUNS) -- $(ARGS)
endif

sweep-all: ## every task with demos x every method x SWEEP_SEEDS, plus SPFFO with K = 1, 2, 8 (a GPU job)
	$(SPFFO) sweep --all --seeds $(SWEEP_SEEDS) --max-epochs $(EPOCHS) --runs $(RUNS) -- $(ARGS)

table: ## results/table2.{md,csv}, the fidelity table, results/biped.md and the figures from runs/
	@# a fresh clone has no runs/ yet: the tables then come from the stored rows alone (a RUNS
	@# given by hand must exist, so that a typo is an error, not an empty table)
	$(if $(filter runs,$(RUNS)),@mkdir -p runs)
	$(SPFFO) table --runs $(RUNS) --out results

readme-table: ## README.md's results table and speed lines, regenerated from the files in results/ they cite
	$(PY) experiments/readme_table.py --readme README.md

# One page (about 160 kB, not committed): spffo_jax.spffo's public names, Demonstrations included.
docs: ## the API page from the docstrings (pdoc): docs/api/spffo_jax/spffo.html
	$(PY) -m pdoc -d markdown --no-search --no-show-source -o docs/api spffo_jax.spffo

bench: ## E-step and EM-step benchmark: results/bench_inference_<cpu,gpu>.{json,md}
	$(PY) experiments/bench_inference.py --out results $(BENCH_ARGS)

bench-envs: ## env steps/s of the nine tasks: results/bench_envs_<cpu,gpu>.md
	$(PY) experiments/bench_envs.py --out results $(BENCH_ARGS)

bench-recovery: ## option recovery of the default fit on generated non-Markov problems: results/recovery.{md,png}
	$(PY) experiments/bench_recovery.py --out results $(BENCH_ARGS)

demos: ## make the datasets of every task with an expert (TASKS="biped ant" for a subset; MISSING=1 only those not on this machine)
	$(SPFFO) demos $(if $(TASKS),--tasks $(TASKS)) $(if $(MISSING),--missing)

stages: ## the staged memory tasks: success of every method (results/stages.md)
	$(PY) experiments/stages.py $(ARGS)

# Fresh draws of the staged tasks' demos, kept apart from the shipped ones for checking that a
# recipe is not tuned to them: other generator seeds, fewer demos, more action noise. Their cards
# are committed (data/demos/draws/<draw>/); the .npz files are regenerated bit for bit on the CPU.
DRAWS = s1:1:0.3:2/3 s2:2:0.4:1/2 s3:3:0.35:1/2
draws: ## the fresh draws of the staged demos (data/demos/draws/s1, s2, s3: seeds 1, 2, 3; 2/3, 1/2, 1/2 of the demos; noise 0.3, 0.4, 0.35)
	@for d in $(DRAWS); do set -- $$(echo $$d | tr : ' '); \
	  $(PY) experiments/make_demos.py --tasks patrol cue patrol_signal --seed $$2 --staged-noise $$3 \
	    --num-fraction $$4 --out data/demos/draws/$$1 $(if $(MISSING),--missing) || exit 1; \
	done

# Harder variants of the staged demos, for results/stages_hard.md: patrol with 8, 16 and 32 demos
# (the first demos of the shipped set: the same generator seed), and patrol_long (envs/registry.py:
# a 30 m stem, 3000-step episodes, memory spans of 500-1500 steps). Cards committed
# (data/demos/variants/<variant>/), the .npz files regenerated bit for bit on the CPU.
VARIANTS = patrol_n8:patrol:8 patrol_n16:patrol:16 patrol_n32:patrol:32 patrol_long:patrol_long:96 patrol_far:patrol_far:96
variants: ## the harder variants of the staged demos (data/demos/variants/: patrol with 8, 16, 32 demos; patrol_long)
	@for v in $(VARIANTS); do set -- $$(echo $$v | tr : ' '); \
	  $(PY) experiments/make_demos.py --tasks $$2 --num $$3 --seed 0 --out data/demos/variants/$$1 \
	    $(if $(MISSING),--missing) || exit 1; \
	done

stages-draws: ## the staged tasks on the shipped demos beside the fresh draws, from the stored rows (results/stages_draws.md)
	$(PY) experiments/stages_sets.py draws $(ARGS)

stages-hard: ## the staged tasks' harder variants and their checks, from the stored rows (results/stages_hard.md)
	$(PY) experiments/stages_sets.py hard $(ARGS)

clean: ## remove runs/, caches and the built API page
	rm -rf runs .pytest_cache .jax_cache docs/api
