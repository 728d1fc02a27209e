"""SPFFO's settings: `Config`, every field with its default and why (objective.py trains by it).

The training fields every method shares are checked in training/checks.py; the rest here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from spffo_jax.spffo import constraints as cons, warm_start
from spffo_jax.spffo.models import LOG_STD_MAX, LOG_STD_MIN
from spffo_jax.training import checks as training_checks


@dataclasses.dataclass(frozen=True)
class Config:
    """SPFFO settings; the defaults follow the paper's Table 3 where it gives a value."""

    num_options: int = 4
    hidden_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4  # Table 3
    batch_size: int = 64  # Table 3
    max_epochs: int = 3000  # Table 3
    grad_clip: float = 1.0  # Table 3
    patience: int | None = 300  # epochs without a held-out improvement; None never stops early
    seed: int = 0
    eval_every: int = 10  # epochs per compiled chunk; held-out evaluation and early stopping between chunks
    # Initialisations per seed, one vmap axis with the seeds; each seed keeps the one with the best
    # validation score (heldout_score). EM falls into bad optima on some inits (3 of 16 on the 3-goal point
    # problem, recovery 0.54-0.62 against 1.0), which the held-out score ranks last every time;
    # 4 restarts cost 2.5x one fit on the 2-core CPU (results/restarts.md).
    restarts: int = 4
    # The demos split three ways (training/split.py): training, validation (early stopping and the
    # choice among restarts score it) and test (nothing of the fit sees it: the reported test
    # log-likelihood and option recovery). 60/20/20 by default; test_fraction = 0 holds none out.
    validation_fraction: float = 0.2
    test_fraction: float = 0.2
    split_seed: int = 0  # the split is shared by all training seeds, so they are comparable
    min_usage: float | None = 0.05  # option-usage constraint epsilon; None switches it off
    usage_step_size: float = 5.0  # dual step size of the usage constraint
    stay_bias: float = 2.0  # prior logit of o_t = o_{t-1} in pi_H (models.OptionPolicy)
    # Weight eps / K of every valid step on every pi_L head in the M-step, (1 - eps) gamma on top
    # (expected_log_likelihood). 0 is plain EM. With eps > 0 each head also learns a passable
    # action away from its own option's states, where a closed-loop policy that switches a
    # step early or late asks it to act.
    head_smoothing: float = 0.0
    # Train on the training trajectories cut into pieces of this many steps (Demonstrations.windows),
    # each starting its chain afresh; None trains on whole trajectories. With few long demos (the
    # biped's 20 x 1000 steps) one batch of 64 is the whole training set and an epoch is one Adam
    # step; 100-step pieces make it three steps for the same work. Held-out scores use whole ones.
    # "auto" (the default): pieces.memory_window of the training demos, None without decisions.
    train_window: int | str | None = "auto"
    # E-step by associative scan (True) or sequential scan (False); None picks by backend, K and
    # T (inference.choose_smoother): parallel on accelerators for small K, where its O(log T)
    # depth wins (results/bench_inference_gpu.md), sequential on CPU and for large K, where the
    # parallel one's O(T K^3) work makes it slower.
    parallel_inference: bool | None = None
    task_constraints: tuple[cons.Constraint, ...] = ()  # e.g. the biped's Table 1 limits
    # Where restart 0 of each seed starts EM (the other restarts start at random, and the
    # held-out likelihood chooses), from labels drawn with that training seed (k-means seeds,
    # so the seeds are independent fits; the labels cost S times one): "linear_hmm", the options of a switching linear regression
    # fitted by exact EM; "residual_clusters", k-means of what a linear fit of the action on the
    # observation leaves unexplained; "piece_mixture", a mixture of linear regressions with one
    # option per piece of min_dwell steps (10 without it): the start for options that persist;
    # "decision_points", each step labelled with its demo's next choice where demos disagree
    # from the same state: the start for options that carry a rare choice; "random"; or "auto":
    # each restart its own start (warm_start.AUTO_STARTS: linear_hmm, decision_points,
    # piece_mixture, random), the validation score choosing, so that no task has to be told
    # which start suits it. Labels given to `fit(..., init_labels=...)` override it and start
    # every restart. "auto" is the default since 2026-12-25: with min_std, train_window="auto",
    # decision_thresholds and decision_weight below it won 11 of 12 staged demo sets at one seed
    # (results/defaults_study.md), and kept the recovery grid and the biped (results/README.md).
    init: str = "auto"
    # Adam steps whose M-step weighs Q with the warm start's labels instead of the E-step's
    # posterior; EM refines from there. Without labels (init="random" and none given) it does
    # nothing. (Steps, not epochs: the step counter is what the train step sees.) Long enough
    # for the heads to converge on the labels: handed EM after 200 steps (200 epochs of 51
    # demos) a hidden-stage fit ended at 0.66 of the stage (held-out 0.43 per step), after 1000
    # at 0.93 (0.59) (results/README.md, option recovery). LABELS_THROUGHOUT never lets go.
    label_warmup_steps: int = 1000
    # decision_points' run thresholds (low, high), fractions of its top action spread: a step is
    # in a decision while the spread stays above low S, and a run counts if it peaks above high S
    # (warm_start.decision_runs). They also set train_window="auto"'s memory spans. Noisier demos
    # raise the spread of ordinary steps towards S, so low thresholds then cut noise into decisions
    # (results/defaults_study.md: patrol's labels on fresh draws), hence a default above the
    # detector's own (warm_start.DECISION_THRESHOLDS, tuned on the shipped demos).
    decision_thresholds: tuple[float, float] = (0.3, 0.6)
    # The M-step's pi_L term weighs each action dimension's log-density with its own
    # stop-gradient sigma^(2 nll_beta) (models.beta_weighted_log_prob). 0 is EM's Q. The E-step,
    # the held-out score and the reported likelihood stay exact whatever its value.
    nll_beta: float = 0.0
    # Mean steps an option of the posterior lasts, at least (constraints.min_option_dwell): a
    # prior on how often the hidden variable changes. None leaves EM free to switch. With it,
    # the validation score that early stopping and the restarts use is penalised for switching
    # more often than that (heldout_score), and init="piece_mixture" sorts D-step pieces.
    min_dwell: float | None = None
    # A floor on every pi_L head's std, in action units; None keeps models.LOG_STD_MIN (e^-5).
    # Why: with a scripted expert the likelihood pays log 2 per step for halving a std that
    # is already far below any difference that matters, so EM spends its options on motion
    # phases that fit the mean a little more precisely everywhere rather than on a hidden
    # stage that changes the action a lot at a few steps. On patrol EM left the next-target
    # options for phases (held-out 3.46 -> 4.78 per step); with the floor at 0.2-0.3 (the
    # demos' action std is 0.21-0.29) the next-target options score higher than the options
    # EM finds, and EM started there keeps them (results/README.md). The whole model uses it:
    # E-step, M-step, held-out score and the stochastic policy. The default 0.3 is three times
    # the recovery families' action noise, which still separates their modes.
    min_std: float | None = 0.3
    # The held-out score's share of weight on the validation demos' decision steps (the steps of
    # warm_start.decision_runs at decision_thresholds, found on those demos); the other valid steps
    # share the rest. None weighs every step the same (the log-likelihood per step). It changes
    # what early stopping and the restarts rank by, never the reported held-out or test
    # log-likelihood (objective.heldout_score, pieces.decision_weights). Why 0.5 by default: on
    # patrol's fresh draw the restart that carried the stage lost by the plain score to a random
    # one that did not (results/README.md, 6h).
    decision_weight: float | None = 0.5

    def __post_init__(self):
        if isinstance(self.decision_thresholds, list):  # from JSON
            object.__setattr__(self, "decision_thresholds", tuple(self.decision_thresholds))
        shared = training_checks.shared(self)
        checks = {
            **shared,
            "train_window": self.train_window == "auto" or shared["train_window"],
            "min_usage": self.min_usage is None or 0.0 <= self.min_usage * self.num_options <= 1.0,
            "head_smoothing": 0.0 <= self.head_smoothing <= 1.0,
            "label_warmup_steps": self.label_warmup_steps >= 0,
            "init": self.init in warm_start.INITS,
            "nll_beta": 0.0 <= self.nll_beta <= 1.0,
            "decision_thresholds": isinstance(self.decision_thresholds, tuple) and len(self.decision_thresholds) == 2
            and 0.0 < self.decision_thresholds[0] <= self.decision_thresholds[1] <= 1.0,
            "min_dwell": self.min_dwell is None or self.min_dwell >= 1.0,
            "decision_weight": self.decision_weight is None or 0.0 < self.decision_weight < 1.0,
            "min_std": self.min_std is None or np.exp(LOG_STD_MIN) <= self.min_std < np.exp(LOG_STD_MAX),
        }
        training_checks.require(self, checks)

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["task_constraints"] = [c.name for c in self.task_constraints]
        return out


#: label_warmup_steps for a model fitted on given labels throughout (no EM): a diagnostic.
LABELS_THROUGHOUT = 2**31 - 1
