"""The recurrent BC reference acts in closed loop as it was trained: one model, stepped or scanned."""

import jax
import numpy as np

from experiments import recurrent_bc
from spffo_jax.spffo.models import Normalizer


def test_the_stepped_policy_reproduces_the_trained_scan_and_remembers():
    model = recurrent_bc.RecurrentBC(hidden=8, act_dim=2)
    obs = jax.random.normal(jax.random.PRNGKey(0), (12, 4))
    params = model.init(jax.random.PRNGKey(1), obs)
    norm = Normalizer(np.full(4, 0.5, np.float32), np.full(4, 2.0, np.float32))
    scanned = np.clip(np.asarray(model.apply(params, (obs - 0.5) / 2.0)), -1, 1)
    init_carry, policy_fn = recurrent_bc.policy(model, norm)
    h, stepped = init_carry(), []
    for s in obs:
        a, h = policy_fn(params, h, s, None)
        stepped.append(a)
    np.testing.assert_allclose(np.stack(stepped), scanned, rtol=1e-5, atol=1e-6)
    # The action at t depends on what came before: the same last observation after another past differs.
    other = obs.at[:6].set(-obs[:6])
    assert not np.allclose(model.apply(params, other)[-1], model.apply(params, obs)[-1])
    # ... but not on the observation at t + 1 (a_t = head(h_{t-1}, s_t)).
    later = obs.at[7].set(obs[7] + 3.0)
    np.testing.assert_allclose(model.apply(params, later)[:7], model.apply(params, obs)[:7], rtol=1e-6)


def test_fit_lowers_the_held_out_error_on_a_tiny_dataset():
    from spffo_jax.data import synthetic

    ds = synthetic.switching_linear(num_trajectories=10, horizon=40, num_modes=2, seed=0)
    _, _, _, err_short = recurrent_bc.fit(ds, steps=1, seed=0, hidden=8, batch=4)
    _, _, _, err_long = recurrent_bc.fit(ds, steps=150, seed=0, hidden=8, batch=4)
    assert np.isfinite(err_long) and err_long < 0.5 * err_short


def test_a_fit_cut_at_a_checkpoint_goes_on_to_the_uninterrupted_fit(tmp_path, monkeypatch):
    """A device call's time limit may kill the fit: resumed from its folder it reaches the same
    parameters as a fit never interrupted (its Adam state and batch draws restored too)."""
    from spffo_jax.data import synthetic

    ds = synthetic.switching_linear(num_trajectories=10, horizon=20, num_modes=2, seed=0)
    monkeypatch.setattr(recurrent_bc, "SAVE_EVERY", 4)
    whole = recurrent_bc.fit(ds, steps=12, seed=0, hidden=8, batch=4)[1]
    cut = tmp_path / "fit"
    recurrent_bc.fit(ds, steps=8, seed=0, hidden=8, batch=4, checkpoint_dir=cut)  # "killed" after step 8
    saved = (cut / "gru_fit.msgpack").read_bytes()
    resumed = recurrent_bc.fit(ds, steps=12, seed=0, hidden=8, batch=4, checkpoint_dir=cut)[1]
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert (cut / "gru_fit.msgpack").read_bytes() != saved  # it went on and saved step 12
    again = recurrent_bc.fit(ds, steps=12, seed=0, hidden=8, batch=4, checkpoint_dir=cut)[1]  # done: no step more
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
