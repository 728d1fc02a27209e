"""SPFFO: the method (api.py: `fit`, `Config`, ... as ``spffo.fit``) and its pieces: the
chain's potentials (models.py), the settings (config.py), where EM starts (warm_start.py), the
E-step and the Lagrangian M-step (objective.py, constraints.py, features.py), the fitted
model's policy (policy.py), a saved model read back (saved.py) and the tabular model (tabular.py).

``from spffo_jax import spffo`` gives the public API of api.py, loaded on first use: importing
a piece (``spffo_jax.spffo.models``) does not load the rest.

Start here (`make docs` renders this page from the docstrings):

- `fit` (with `Config`, whose fields and defaults are listed below) returns a `FitResult`;
- `segment` (Viterbi options), `posterior` (log p(o_t | demo)) and `log_likelihood` read a fit;
- `make_policy` turns it into a policy to act with, one step at a time;
- `load_model` reads back a run that `spffo train` saved, for all of the above;
- `Demonstrations` holds the data: `Demonstrations.create`, `load` / `save` (our .npz),
  `from_minari` / `to_minari`, `from_hdf5` / `to_hdf5`.

```python
import jax
from spffo_jax import spffo
from spffo_jax.data import Demonstrations

ds = Demonstrations.load("demos.npz")
result = spffo.fit(ds, spffo.Config(num_options=4), seeds=[0])
options = spffo.segment(result, ds)                   # [N, T], -1 on padding
model = spffo.load_model("runs/mine")                 # what `spffo train --out runs/mine` saved
params, init_carry, act = spffo.make_policy(model, sample_option=False)
action, carry = act(params, init_carry(), ds.obs[0, 0], jax.random.key(0))
```
"""

from spffo_jax._lazy import exports

_EXPORTS = frozenset({
    # api.py
    "METHOD", "check", "fit", "normalizer_for", "spec",
    # saved.py: a saved run read back
    "load_model",
    # re-exported by api.py: the settings (config.py) and the train step's public names (objective.py)
    "LABELS_THROUGHOUT", "Batch", "Config", "TrainState", "constraint_set", "e_step", "expected_log_likelihood",
    "heads", "heldout_score", "init_state", "label_posterior", "learner", "log_likelihood_per_step", "make_batch",
    "make_model",
    "make_train_chunk", "make_train_step", "marginal_log_likelihood", "potentials", "with_features",
    # policy.py
    "PolicyCarry", "choose_option", "initial_carry", "log_likelihood", "make_policy", "posterior", "segment",
    # models.py, the data container and the fit's result
    "ChainPotentials", "Normalizer", "Demonstrations", "FitResult", "from_loop",
})
# Every name loads through api.py, which imports or re-exports it.
__getattr__, __dir__, __all__ = exports(__name__, dict.fromkeys(_EXPORTS, "api"), globals())
