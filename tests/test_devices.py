"""The seed axis sharded over two host devices gives the one-device results (run in a subprocess,
since the device count is fixed when JAX starts)."""

import subprocess
import sys
import textwrap

from tests.helpers import REPO

SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, jax.numpy as jnp, numpy as np
    from tcblran_jax import devices as devices_lib, losses, model, train, windows

    assert len(jax.devices()) == 2
    spec = model.ModelSpec(obs_dim=8, input_dim=1, hidden=16)
    weights = losses.LossWeights(k_m=4, k_tm=2)
    cfg = train.StepConfig(spec=spec, weights=weights, batch_size=8, num_blocks=2, tc_start_epoch=0, lr=0.01, lr_decay=0.5,
                           decay_epochs=(3,), weight_decay=0.1, grad_clip=0.05)
    rng = np.random.default_rng(0)
    win = train.windows_to_device(windows.training_windows(rng.normal(size=(16, 8)), rng.uniform(-1, 1, (15, 1)), 4), 4)
    results = {}
    for devices in (1, 2):
        for batching in ("map", "vmap"):
            mesh = devices_lib.seed_mesh(4, devices)
            st = devices_lib.shard_seeds(train.init_seeds(*train.seed_keys(0, 4), cfg=cfg), mesh)
            st, metrics = train.run_epochs_seeds(st, devices_lib.replicate(win, mesh), jnp.int32(0), cfg=cfg,
                                                 num_epochs=5, mesh=mesh, batching=batching)
            assert len(st.params["A"].sharding.device_set) == devices
            results[devices, batching] = jax.tree.leaves(jax.tree.map(np.asarray, st.params))
    for key, leaves in results.items():
        for a, b in zip(leaves, results[1, "map"]):
            if key[1] == "map":
                np.testing.assert_array_equal(a, b)  # the same per-seed program: bit for bit
            else:
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    print("ok")
""")


def test_two_host_devices_match_one():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("ok")
