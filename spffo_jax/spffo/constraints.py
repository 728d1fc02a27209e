"""Constraints of the SPFFO M-step, handled by a Lagrangian with projected dual ascent.

The M-step solves  min_theta max_{lambda >= 0}  L(theta, lambda) = -Q(theta) + sum_j lambda_j c_j(theta)
for constraints c_j(theta) <= 0 (or = 0). Each train step takes one Adam step on theta and
one dual step  lambda_j <- max(0, lambda_j + eta_j c_j(theta))  (no projection for
equalities), so a violated constraint's multiplier grows until the primal step respects it.

Normalisation of pi_H, the constraint the paper names, holds exactly in the neural model
(softmax head, models.py) and yields the closed-form M-step of the tabular model
(tabular.py); it therefore needs no multiplier here. What goes through this module:
  - option usage: every option keeps an average mass >= epsilon (no collapse onto one);
  - option dwell: the posterior's segments last at least D steps on average (a prior on how
    often the hidden variable changes; see `min_option_dwell`);
  - task constraints: a slot that later issues fill (the biped's Table 1 physics limits).

A constraint is a function of `ConstraintInputs` returning c (any shape, each entry a
separate constraint with its own multiplier). It must be differentiable in the policy
outputs: those carry the gradient to theta.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


class ConstraintInputs(NamedTuple):
    """What a constraint may look at: a batch, its fixed posterior and the model's heads."""

    obs: Float[Array, "B T ds"]  # raw (unnormalised) observations
    act: Float[Array, "B T da"]
    mask: Bool[Array, "B T"]
    # p(o_t | tau), zero on padding. Held fixed, unless a constraint sets needs_posterior_grad:
    # then it is differentiated through the forward-backward pass.
    gamma: Float[Array, "B T K"]
    log_pi_h: Float[Array, "B T K+1 K"]  # differentiable in theta
    act_mean: Float[Array, "B T K da"]  # differentiable in theta
    act_log_std: Float[Array, "B T K da"]
    # constraint name -> what its `precompute` made of these trajectories, arrays [B, T, ...]
    features: dict | None = None
    # p(o_{t-1} = i, o_t = j | tau), zero at t = 0 and on padding; like gamma, live only for a
    # constraint with needs_posterior_grad. None where a caller has no pairwise posterior.
    xi: Float[Array, "B T K K"] | None = None


class Constraint(NamedTuple):
    """c(inputs) <= 0 (inequality) or == 0 (equality), with its dual step size and initial lambda.

    `needs_posterior_grad`: the constraint is a function of the posterior itself, so the
    train step differentiates gamma through the E-step (about twice the cost of a step).
    `precompute(obs [N, T, ds], act [N, T, da], mask [N, T])`: per-step arrays [N, T, ...] that
    depend on the data only (e.g. a linearised simulator), made once before training and handed
    to `fn` as `inputs.features[name]` for the trajectories of each batch.
    """

    name: str
    fn: Callable[[ConstraintInputs], Array]
    equality: bool = False
    step_size: float = 0.1
    init_multiplier: float = 0.0
    needs_posterior_grad: bool = False
    precompute: Callable[[Array, Array, Array], Any] | None = None


def option_usage(inputs: ConstraintInputs) -> Float[Array, "K"]:
    """u_k = mean over valid steps of p(o_t = k | tau): each option's average posterior mass."""
    weights = inputs.mask.astype(inputs.gamma.dtype)
    return jnp.einsum("btk,bt->k", inputs.gamma, weights) / jnp.maximum(weights.sum(), 1.0)


def min_option_usage(epsilon: float, step_size: float = 1.0) -> Constraint:
    """c_k = epsilon - u_k(theta) <= 0 for every option k (no collapse onto a few options).

    u_k depends on theta through the E-step (both pi_H and pi_L shape the posterior), so the
    constraint is differentiated through forward-backward.
    """
    return Constraint(
        "option_usage", lambda inputs: epsilon - option_usage(inputs), step_size=step_size, needs_posterior_grad=True
    )


def switch_rate(xi: Float[Array, "B T K K"], mask: Bool[Array, "B T"]) -> Float[Array, ""]:
    """Expected option switches per valid transition: sum_t sum_{i != j} xi_t(i, j) over the
    number of (t-1, t) pairs that are both valid."""
    switches = jnp.sum(xi * (1.0 - jnp.eye(xi.shape[-1], dtype=xi.dtype)))
    pairs = jnp.sum(mask[:, 1:] & mask[:, :-1])
    return switches / jnp.maximum(pairs, 1).astype(xi.dtype)


def min_option_dwell(steps: float, step_size: float = 50.0) -> Constraint:
    """c = switch_rate - 1 / steps <= 0: the posterior's options last `steps` steps on average.

    Why: maximum likelihood ranks options by how many steps they sharpen. Where the hidden
    variable changes the action on a few steps only (a cue read at the start and acted on at a
    junction), EM prefers options that cut every trial into motion phases, which a Markov
    policy could tell apart from the state anyway, and switch several times per trial. A dwell
    prior excludes such segmentations; what is left to explain with options is what persists.
    The switch count is a function of the posterior, so the constraint is differentiated
    through forward-backward. Its step size is large because c is a rate (about 1e-2).
    """
    if not steps >= 1.0:
        raise ValueError(f"min_option_dwell: steps must be >= 1, got {steps!r}")

    def fn(inputs: ConstraintInputs):
        if inputs.xi is None:
            raise ValueError("option_dwell needs the pairwise posterior xi in ConstraintInputs")
        return switch_rate(inputs.xi, inputs.mask) - 1.0 / steps

    return Constraint("option_dwell", fn, step_size=step_size, needs_posterior_grad=True)


class DualState(NamedTuple):
    """One multiplier array per constraint, shaped like that constraint's value."""

    multipliers: tuple[Array, ...]


def _per_constraint(constraints: Sequence[Constraint], inputs) -> tuple[ConstraintInputs, ...]:
    """One ConstraintInputs per constraint: `inputs` itself if it is a single one (shared)."""
    if isinstance(inputs, ConstraintInputs):
        return (inputs,) * len(constraints)
    if len(inputs) != len(constraints):
        raise ValueError(f"{len(inputs)} constraint inputs for {len(constraints)} constraints")
    return tuple(inputs)


def init_duals(constraints: Sequence[Constraint], inputs) -> DualState:
    """Multipliers at each constraint's `init_multiplier`, shaped like its value on `inputs`
    (one ConstraintInputs for all, or one per constraint)."""
    shapes = [jax.eval_shape(c.fn, x).shape for c, x in zip(constraints, _per_constraint(constraints, inputs))]
    return DualState(tuple(jnp.full(s, c.init_multiplier, jnp.float32) for c, s in zip(constraints, shapes)))


def evaluate(constraints: Sequence[Constraint], inputs) -> tuple[Array, ...]:
    """c_j of every constraint on `inputs` (one ConstraintInputs for all, or one per constraint)."""
    return tuple(jnp.asarray(c.fn(x), jnp.float32) for c, x in zip(constraints, _per_constraint(constraints, inputs)))


def penalty(values: Sequence[Array], duals: DualState) -> Array:
    """sum_j lambda_j c_j(theta), the multipliers held fixed (they move only by dual ascent)."""
    total = jnp.zeros((), jnp.float32)
    for value, lam in zip(values, duals.multipliers):
        total = total + jnp.sum(jax.lax.stop_gradient(lam) * value)
    return total


def dual_ascent(constraints: Sequence[Constraint], values: Sequence[Array], duals: DualState) -> DualState:
    """lambda <- max(0, lambda + eta c) for inequalities, lambda + eta c for equalities."""
    new = []
    for c, value, lam in zip(constraints, values, duals.multipliers):
        lam = lam + c.step_size * jax.lax.stop_gradient(value)
        new.append(lam if c.equality else jnp.maximum(lam, 0.0))
    return DualState(tuple(new))


def violation(constraints: Sequence[Constraint], values: Sequence[Array], tol: float = 1e-6) -> tuple[Array, ...]:
    """Fraction of each constraint's entries that are violated (|c| > tol for equalities)."""
    out = []
    for c, value in zip(constraints, values):
        bad = jnp.abs(value) > tol if c.equality else value > tol
        out.append(jnp.mean(bad.astype(jnp.float32)))
    return tuple(out)
