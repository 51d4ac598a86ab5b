"""Windows gathered by index from the trajectories (windows.Series) are the materialised ones,
batch for batch, and training on either is bit for bit the same."""

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import data as data_lib
from tcblran_jax import train as train_lib
from tcblran_jax import windows as windows_lib


def _dataset(lengths=(40, 27, 33)):
    rng = np.random.default_rng(0)
    trajectories = [(rng.normal(size=(t, 5)), rng.uniform(-1, 1, (t - 1, 2))) for t in lengths]
    y, u = trajectories[0]
    scaler = data_lib.Scaler.fit(np.concatenate([a for a, _ in trajectories]))
    return data_lib.Dataset(y_train=y, u_train=u, scaler=scaler, state_basis=np.eye(5), dt=0.1, eval_y=None,
                            eval_u=None, info={}, extra_train=tuple(trajectories[1:]))


def test_every_gathered_batch_is_the_materialised_one():
    dataset, horizon, batch = _dataset(), 6, 8
    windows = train_lib.windows_to_device(windows_lib.dataset_windows(dataset, horizon, batch), horizon)
    series = jax.device_put(windows_lib.dataset_series(dataset, batch))
    assert series.starts.shape[0] == windows.y.shape[0] == (5 + 3 + 4) * batch
    for block in range(series.starts.shape[0] // batch):
        gathered = series.block(block * batch, batch, horizon)
        sliced = train_lib.batch_of(windows, block * batch, batch, horizon)
        for a, b in zip(gathered, sliced):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_training_on_the_series_is_bit_identical_to_training_on_the_windows():
    from tcblran_jax import losses, model as model_lib

    dataset, horizon, batch = _dataset(), 4, 8
    spec = model_lib.ModelSpec(obs_dim=5, input_dim=2, latent_dim=3, hidden=8)
    cfg = train_lib.StepConfig(spec=spec, weights=losses.LossWeights(k_m=4, k_tm=2), batch_size=batch, num_blocks=12,
                               tc_start_epoch=0, lr=0.01, lr_decay=0.5, decay_epochs=(), weight_decay=0.1, grad_clip=0.05)
    init, shuffle = train_lib.seed_keys(0, 2)
    state = train_lib.init_seeds(init, shuffle, cfg=cfg)
    windows = train_lib.windows_to_device(windows_lib.dataset_windows(dataset, horizon, batch), horizon)
    series = jax.device_put(windows_lib.dataset_series(dataset, batch))
    copy = lambda st: jax.tree.map(jnp.array, st)  # noqa: E731  (the chunk donates its state)
    a, _ = train_lib.run_epochs_seeds(copy(state), windows, jnp.int32(0), cfg=cfg, num_epochs=3)
    b, _ = train_lib.run_epochs_seeds(copy(state), series, jnp.int32(0), cfg=cfg, num_epochs=3)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
