"""Every learner behind one small interface, so the pipeline needs no per-method flags.

A `Method` says what the pipeline must know of a learner:

    config(**fields)                   its Config, from the fields it has (unknown ones: ValueError)
    spec(ds, cfg, supplementary)       a FitResult without parameters: config, normaliser, sizes,
                                       split; what its policies need before a fit exists
    fit(ds, cfg, seeds, ...)           -> FitResult (the host loop's options pass through)
    policies(result)                   {variant: (init_carry, policy_fn)} for envs.rollout, with
                                       policy_fn(params, carry, obs, key) -> (action, carry)
    segment(result, ds, index)         per-step option labels [N, T] (methods with options)

and a few facts: whether it has options (K), needs supplementary (imperfect) demos, learns
online in the env, and trains on demonstration batches (which `train_window` cuts).
`METHODS` is the registry; Table 2's rows and the CLI's choices come from it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping


from spffo_jax.data import DataError, Demonstrations
from spffo_jax.spffo.models import Normalizer
from spffo_jax.training import loop, split as splits
from spffo_jax.training.result import FitResult, without_params


@dataclasses.dataclass(frozen=True)
class Method:
    key: str  # the CLI's --method
    label: str  # the name Table 2 uses
    module: str  # where its Config, fit, make_policy (and segment) live
    has_options: bool = False
    supplementary: bool = False  # fit takes imperfect demonstrations too (ISW-BC, DVL)
    online: bool = False  # fit interacts with the env (epochs are its iterations)
    variants: Mapping[str, dict] = dataclasses.field(default_factory=lambda: {"deterministic": {}})
    fixed: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # Config fields the method pins

    def _module(self):
        import importlib

        return importlib.import_module(self.module)

    @property
    def config_cls(self) -> type:
        return self._module().Config

    @property
    def windowed(self) -> bool:
        """Trains on batches of demonstration trajectories, which `train_window` cuts (not ISW-BC
        and DVL, whose batches join two datasets, nor the online Option-GAIL)."""
        return not (self.supplementary or self.online)

    def config(self, **fields):
        """The Config from `fields` (those it lacks are an error naming the valid ones)."""
        cls = self.config_cls
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - names)
        if unknown:
            raise ValueError(f"{', '.join(unknown)}: not a field of {self.label}'s Config ({', '.join(sorted(names))})")
        clash = {k: v for k, v in fields.items() if k in self.fixed and v != self.fixed[k]}
        if clash:
            raise ValueError(f"{self.label} is defined by {dict(self.fixed)}; drop {', '.join(clash)}")
        try:
            return cls(**{**fields, **self.fixed})
        except (TypeError, ValueError) as e:
            raise ValueError(f"{self.label} config: {e}") from None

    def check(self, ds: Demonstrations, cfg, seeds) -> None:
        """ValueError (one line) where a fit of `ds` with `cfg` and `seeds` would fail: what the
        commands check before they write anything, rather than let the fit fail after."""
        loop.check_seeds(seeds)
        try:
            split = splits.of(ds, cfg)
        except DataError as e:
            raise ValueError(str(e)) from None
        if self.has_options:
            steps = int(ds.mask[split.train].sum())
            if cfg.num_options > steps:  # the warm starts' k-means needs a step per option, at least
                raise ValueError(f"{cfg.num_options} options, more than the {steps} valid steps of the training split")
        own = getattr(self._module(), "check", None)  # the method's own (spffo.check)
        if own is not None:
            own(ds, cfg)

    def spec(self, ds: Demonstrations, cfg, supplementary: Demonstrations | None = None) -> FitResult:
        """What the policies need before the fit: its normaliser is the one fit computes."""
        split = splits.of(ds, cfg)
        if self.supplementary:  # normalised with the statistics of both datasets' training trajectories
            from spffo_jax.baselines import iswbc

            normalizer = iswbc.union_batch(ds, supplementary, cfg)[2]
        else:
            train = ds.subset(split.train)
            normalizer = Normalizer.fit(train.obs, train.mask)
        return without_params(self.key, cfg, normalizer, ds.obs_dim, ds.act_dim, split)

    def fit(self, ds: Demonstrations, cfg, seeds, *, supplementary: Demonstrations | None = None, env=None,
            **run) -> FitResult:
        """Fit every seed at once; `run`: out_dir, resume, progress, evaluate, evaluate_every, callback."""
        extra = {}
        if self.supplementary:
            if supplementary is None:
                raise ValueError(f"{self.label} needs supplementary (imperfect) demonstrations")
            extra["supplementary"] = supplementary
        if self.online:
            extra["env"] = env
        return self._module().fit(ds, cfg, seeds=seeds, **extra, **run)._replace(method=self.key)

    def policies(self, result: FitResult) -> dict[str, tuple[Callable | None, Callable]]:
        """{variant: (init_carry, policy_fn)}; `result` may be a spec (no parameters)."""
        make = self._module().make_policy
        return {name: make(result, **kwargs)[1:] for name, kwargs in self.variants.items()}

    def segment(self, result: FitResult, ds: Demonstrations, index: int = 0):
        """Per-step option labels [N, T] (-1 on padding), or None for a method without options."""
        fn = getattr(self._module(), "segment", None)
        return None if fn is None else fn(result, ds, index)

    def name(self, num_options: int | None = None) -> str:
        """Table 2's row: the label, with K for a method with options run at another K than 4."""
        other = self.has_options and num_options is not None and num_options != DEFAULT_OPTIONS
        return self.label + (f" K={num_options}" if other else "")

    def run_dir(self, num_options: int | None = None) -> str:
        other = self.has_options and num_options is not None and num_options != DEFAULT_OPTIONS
        return self.key + (f"-k{num_options}" if other else "")


DEFAULT_OPTIONS = 4

#: SPFFO's evaluation variants: the most likely option's mean action, the option-marginal
#: mean action under the same belief, and a sampled option (spffo.make_policy).
SPFFO_VARIANTS = {"deterministic": dict(sample_option=False), "marginal": dict(sample_option=False, marginal=True),
                  "stochastic": dict(sample_option=True)}
_OPTION_VARIANTS = {"deterministic": dict(sample=False), "stochastic": dict(sample=True)}

METHODS: dict[str, Method] = {m.key: m for m in (
    Method("spffo", "SPFFO", "spffo_jax.spffo", has_options=True, variants=SPFFO_VARIANTS),
    # The ablation without Lagrangian constraints: plain EM (no option-usage, no physics constraints).
    Method("spffo_plain", "SPFFO (plain EM)", "spffo_jax.spffo", has_options=True, variants=SPFFO_VARIANTS,
           fixed={"min_usage": None, "task_constraints": ()}),
    Method("bc", "BC", "spffo_jax.baselines.bc"),
    Method("pffo", "PFFO", "spffo_jax.baselines.pffo", has_options=True, variants=_OPTION_VARIANTS),
    Method("hips", "HIPS", "spffo_jax.baselines.hips"),
    Method("iswbc", "ISW-BC", "spffo_jax.baselines.iswbc", supplementary=True),
    Method("dvl", "DVL", "spffo_jax.baselines.dvl", supplementary=True),
    Method("option_gail", "Option-GAIL", "spffo_jax.baselines.option_gail", has_options=True, online=True,
           variants=_OPTION_VARIANTS),
)}

#: The offline methods, in Table 2's order.
OFFLINE = tuple(k for k, m in METHODS.items() if not m.online)


def get(key: str) -> Method:
    if key not in METHODS:
        raise ValueError(f"unknown method {key!r}; choose one of {', '.join(METHODS)}")
    return METHODS[key]


def by_label(label: str) -> Method | None:
    """The method whose Table 2 name is `label` (a "K=" suffix allowed), or None."""
    base = label.split(" K=")[0]
    return next((m for m in METHODS.values() if m.label == base), None)
