"""How much of a dataset's hidden mode the current observation alone gives away.

``mode_observability(ds)`` trains a small MLP classifier (flax, Adam) to predict
``ds.mode[n, t]`` from ``ds.obs[n, t]`` alone, on the valid steps of 80% of the
trajectories (the split is by trajectory, so held-out steps come from unseen episodes),
and reports its accuracy on the valid steps of the other 20% against the majority-class
rate: the held-out accuracy of always answering the training set's most common mode.

An accuracy near the majority rate means a flat (Markov) policy cannot know the mode
from where it is: the demonstrations are non-Markov in a way only memory (options)
can fix. An accuracy near 1 means the mode is a function of the state and a flat policy
already "knows" it, however non-Markov the generator was.
"""

from __future__ import annotations

from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from spffo_jax.data import Demonstrations


class _Classifier(nn.Module):
    hidden: tuple[int, ...]
    num_classes: int

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.num_classes)(x)


@partial(jax.jit, static_argnames=("hidden", "num_classes", "steps", "batch", "lr"))
def _train(x, y, key, *, hidden, num_classes, steps, batch, lr):
    model = _Classifier(hidden, num_classes)
    k_init, k_batch = jax.random.split(key)
    params = model.init(k_init, x[:1])
    opt = optax.adam(lr)

    def step(carry, k):
        params, state = carry
        idx = jax.random.randint(k, (batch,), 0, x.shape[0])

        def loss(p):
            logits = model.apply(p, x[idx])
            return optax.softmax_cross_entropy_with_integer_labels(logits, y[idx]).mean()

        grad = jax.grad(loss)(params)
        updates, state = opt.update(grad, state, params)
        return (optax.apply_updates(params, updates), state), ()

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(k_batch, steps))
    return params


def mode_observability(ds: Demonstrations, seed: int = 0, steps: int = 400, hidden: tuple[int, ...] = (64, 64),
                       batch: int = 512, lr: float = 3e-3, test_fraction: float = 0.2) -> dict:
    """Held-out accuracy of predicting the mode from the current observation alone.

    Returns a JSON-ready dict: ``accuracy`` and ``majority`` (held-out rates), ``margin``
    (their difference), ``num_classes``, the step counts and the classifier's settings.
    Inputs are standardised with the training steps' mean and std. Deterministic in ``seed``
    (the split and the training). Needs ``ds.mode`` and at least 2 trajectories.
    """
    if ds.mode is None:
        raise ValueError("mode_observability: the dataset has no mode")
    train_idx, test_idx = ds.split_indices(test_fraction, seed)

    def steps_of(idx):
        m = ds.mask[idx]
        return ds.obs[idx][m].astype(np.float32), ds.mode[idx][m].astype(np.int32)

    x_tr, y_tr = steps_of(train_idx)
    x_te, y_te = steps_of(test_idx)
    mean, std = x_tr.mean(0), x_tr.std(0)
    std = np.where(std > 1e-6, std, 1.0)  # a constant feature stays 0 instead of dividing by 0
    num_classes = int(max(y_tr.max(), y_te.max())) + 1
    params = _train(jnp.asarray((x_tr - mean) / std), jnp.asarray(y_tr), jax.random.PRNGKey(seed),
                    hidden=tuple(hidden), num_classes=num_classes, steps=int(steps), batch=int(batch), lr=float(lr))
    logits = _Classifier(tuple(hidden), num_classes).apply(params, jnp.asarray((x_te - mean) / std))
    accuracy = float(np.mean(np.asarray(jnp.argmax(logits, -1)) == y_te))
    majority = float(np.bincount(y_te, minlength=num_classes).max() / len(y_te))
    return {"accuracy": accuracy, "majority": majority, "margin": accuracy - majority,
            "num_classes": num_classes, "train_steps": int(len(y_tr)), "heldout_steps": int(len(y_te)),
            "heldout_trajectories": int(len(test_idx)), "classifier": {"hidden": list(hidden), "steps": int(steps),
            "batch": int(batch), "lr": float(lr), "seed": int(seed)}}
