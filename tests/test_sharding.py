"""The seed axis sharded over several devices (forced host devices on CPU) gives the same fit."""

import json
import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import json, jax, numpy as np
    from spffo_jax import spffo
    from spffo_jax.data import synthetic
    ds = synthetic.switching_linear(num_trajectories=12, horizon=30, num_modes=2, seed=0)
    cfg = spffo.Config(restarts=1, num_options=2, hidden_sizes=(16,), max_epochs=20, eval_every=10, patience=None)
    sharded = spffo.fit(ds, cfg, seeds=[0, 1, 2, 3], progress=False)
    single = spffo.fit(ds, cfg, seeds=[0, 1, 2, 3], progress=False, devices=jax.devices()[:1])
    leaf = jax.tree.leaves(sharded.params)[0]
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree.leaves(sharded.params), jax.tree.leaves(single.params)))
    try:
        spffo.fit(ds, cfg, seeds=[0, 1, 2], progress=False, devices=jax.devices())
        uneven = "accepted"
    except ValueError as e:
        uneven = str(e)
    print(json.dumps({"devices": len(jax.devices()), "leaf_devices": len(leaf.sharding.device_set),
                      "max_param_diff": diff, "heldout": sharded.selection_score.tolist(),
                      "heldout_single": single.selection_score.tolist(), "uneven": uneven}))
""")


def test_seed_axis_sharded_over_four_host_devices():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 4 and res["leaf_devices"] == 4  # really split over the four devices
    assert res["max_param_diff"] < 1e-4
    assert max(abs(a - b) for a, b in zip(res["heldout"], res["heldout_single"])) < 1e-4
    assert "cannot be split evenly over 4 devices" in res["uneven"]
