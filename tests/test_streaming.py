"""Streaming the training data from host memory in parts of whole episodes (tcblran_jax.streaming):
the parts, the steps a streamed epoch takes (against a loop over materialised windows), an exact
resume, and a run over its budget end to end."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import data as data_lib
from tcblran_jax import devices as devices_lib
from tcblran_jax import losses
from tcblran_jax import model as model_lib
from tcblran_jax import run as run_lib
from tcblran_jax import streaming
from tcblran_jax import train as train_lib
from tcblran_jax import windows as windows_lib

LENGTHS, N, M, BATCH, HORIZON = (40, 27, 33, 18, 36), 5, 2, 8, 4


def _dataset(lengths=LENGTHS):
    rng = np.random.default_rng(0)
    trajectories = [(rng.normal(size=(t, N)), rng.uniform(-1, 1, (t - 1, M))) for t in lengths]
    y, u = trajectories[0]
    scaler = data_lib.Scaler.fit(np.concatenate([a for a, _ in trajectories]))
    return data_lib.Dataset(y_train=y, u_train=u, scaler=scaler, state_basis=np.eye(N), dt=0.1, eval_y=None,
                            eval_u=None, info={}, extra_train=tuple(trajectories[1:]))


def _budget_mb(episodes_per_part_bytes: int) -> float:
    return 2 * episodes_per_part_bytes / streaming.MB


def test_parts_hold_whole_episodes_in_order_within_half_the_budget():
    dataset = _dataset()
    sizes = [streaming.episode_bytes(t, N, M, BATCH) for t in LENGTHS]
    one = windows_lib.trajectories_series(dataset.train_trajectories[:1], dataset.scaler, BATCH)
    assert sizes[0] == sum(a.nbytes for a in one) == 4 * (40 * N + 40 * M + 2 * 40)  # 5 x 8 windows: a start, an end
    assert streaming.group_episodes(dataset.train_trajectories, BATCH, None) is None
    assert streaming.group_episodes(dataset.train_trajectories, BATCH, sum(sizes) / streaming.MB) is None
    groups = streaming.group_episodes(dataset.train_trajectories, BATCH, _budget_mb(sizes[1] + sizes[2]))
    assert groups == [[0], [1, 2], [3, 4]]
    parts = streaming.dataset_parts(dataset, BATCH, _budget_mb(sizes[1] + sizes[2]))
    assert parts.blocks == (5, 3 + 4, 2 + 4)
    assert len({tuple(a.shape for a in p) for p in parts.series}) == 1  # one shape: one compiled program
    whole = windows_lib.dataset_series(dataset, BATCH)
    np.testing.assert_array_equal(parts.series[1].y[:60], whole.y[40:100])  # episodes 1 and 2, scaled alike
    with pytest.raises(config_lib.ConfigError, match=r"train.data_budget_mb=.*over half the budget"):
        streaming.group_episodes(dataset.train_trajectories, BATCH, _budget_mb(sizes[0] - 1))


@pytest.fixture(scope="module")
def streamed():
    """Two seeds' initial state, their step, and the compiled streamed epochs over three parts."""
    dataset, sizes = _dataset(), [streaming.episode_bytes(t, N, M, BATCH) for t in LENGTHS]
    spec = model_lib.ModelSpec(obs_dim=N, input_dim=M, latent_dim=3, hidden=8)
    cfg = train_lib.StepConfig(spec=spec, weights=losses.LossWeights(k_m=HORIZON, k_tm=2), batch_size=BATCH,
                               num_blocks=sum(t // BATCH for t in LENGTHS), tc_start_epoch=0, lr=0.01, lr_decay=0.5,
                               decay_epochs=(2,), weight_decay=0.1, grad_clip=0.05)
    state = train_lib.init_seeds(*train_lib.seed_keys(0, 2), cfg=cfg)
    parts = streaming.dataset_parts(dataset, BATCH, _budget_mb(sizes[1] + sizes[2]))
    mesh = devices_lib.seed_mesh(2)  # the seeds split over two host devices where the tests have them
    program = streaming.StreamedEpochs(parts, 7, train_lib.compile_key(cfg), mesh, "vmap",
                                       train_lib.hyperparameters(cfg))
    state = devices_lib.shard_seeds(state, mesh)
    program.compile(_copy(state), jnp.int32(0), 1)
    groups = streaming.group_episodes(dataset.train_trajectories, BATCH, _budget_mb(sizes[1] + sizes[2]))
    return dataset, cfg, state, parts, groups, program


def _copy(state):
    return jax.tree.map(jnp.array, state)  # the programs donate their state


def test_a_streamed_epoch_takes_the_steps_of_a_loop_over_materialised_windows(streamed):
    dataset, cfg, state, parts, groups, program = streamed
    out, metrics = program(_copy(state), jnp.int32(0), 3)
    step = jax.jit(train_lib.train_step, static_argnames="cfg")
    trajectories = dataset.train_trajectories
    for s in range(2):  # each seed alone, step by step, on windows cut by `windows.training_windows`
        seed = jax.tree.map(lambda a: jnp.asarray(a[s]), state)
        for epoch in range(3):
            losses_seen = []
            for index in streaming.part_order(7, epoch, len(groups)):
                first, *rest = (trajectories[i] for i in groups[index])
                sub = dataclasses.replace(dataset, y_train=first[0], u_train=first[1], extra_train=tuple(rest))
                windows = train_lib.windows_to_device(windows_lib.dataset_windows(sub, HORIZON, BATCH), HORIZON)
                slots, blocks = parts.series[index].starts.shape[0] // BATCH, parts.blocks[index]
                order = np.asarray(streaming.batch_order(seed.shuffle_key, epoch, index, slots, blocks))
                assert sorted(order[:blocks]) == list(range(blocks))  # every batch of the part once
                for block in order[:blocks]:
                    seed, m = step(seed, train_lib.batch_of(windows, int(block) * BATCH, BATCH, HORIZON),
                                   jnp.int32(epoch), cfg=cfg)
                    losses_seen.append(float(m["loss"]))
            np.testing.assert_allclose(float(metrics["loss"][s, epoch]), np.mean(losses_seen), rtol=1e-5)
        for a, b in zip(jax.tree.leaves(seed.params), jax.tree.leaves(out.params)):
            np.testing.assert_allclose(np.asarray(b[s]), np.asarray(a), rtol=1e-5, atol=1e-6)


def test_a_streamed_run_resumes_exactly(streamed):
    *_, state, _, _, program = streamed
    whole, _ = program(_copy(state), jnp.int32(0), 4)
    half, _ = program(_copy(state), jnp.int32(0), 2)
    rest, _ = program(half, jnp.int32(2), 2)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(rest)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_a_run_over_its_data_budget_streams_its_episodes(tmp_path, caplog):
    rng = np.random.default_rng(3)
    ys = [np.cumsum(rng.normal(size=(40, 2)), axis=0) for _ in range(5)]
    us = [rng.uniform(-1, 1, (39, 1)) for _ in range(5)]
    path = tmp_path / "five.npz"  # the last for evaluation, the fourth for early stopping, three to train
    np.savez(path, **{f"y_{i}": y for i, y in enumerate(ys)}, **{f"u_{i}": u for i, u in enumerate(us)}, dt=0.1)
    budget = 2 * streaming.episode_bytes(40, 2, 1, 8) / streaming.MB  # one episode per part
    cfg = {"system": {"name": "from_file", "n_train": None}, "data": {"path": str(path), "split": "validation"},
           "train": {"seeds": 2, "epochs": 4, "batch_size": 8, "early_stopping": True, "data_budget_mb": budget},
           "model": {"hidden": 16}, "peers": [], "run": {"log_every": 2}}
    with caplog.at_level("INFO", logger="tcblran_jax"):
        results = run_lib.train_and_evaluate(config_lib.to_config(cfg), str(tmp_path / "run"))
    assert "streaming the training data in 3 parts" in caplog.text
    assert all(np.isfinite(s["mean"]) for s in results["evaluation"]["per_seed"])
    cfg["train"]["data_budget_mb"] = budget / 4  # smaller than one episode: refused before training
    with pytest.raises(config_lib.ConfigError, match="train.data_budget_mb"):
        run_lib.train_and_evaluate(config_lib.to_config(cfg), str(tmp_path / "refused"))
    assert not (tmp_path / "refused" / "checkpoints").exists()
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [0, 1, 2, 3] and all("loss/validation" in r for r in rows)
