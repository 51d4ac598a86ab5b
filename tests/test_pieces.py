"""The model's pieces (tcblran_jax.pieces): each against an independent reference (the EDMDc peer,
numpy.linalg.lstsq, a NumPy loop), the paper's as the defaults, and a user's piece from outside the
package."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import loading, model as model_lib, peers, pieces
from tcblran_jax import run as run_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.pieces.lifts import monomials
from tcblran_jax.pieces.solve import ridge_solve

CLASSICAL = {"lift": {"_target_": "tcblran_jax.pieces.DictionaryLift", "rank": 2, "degree": 2, "learned": False},
             "readout": {"_target_": "tcblran_jax.pieces.LinearReadout", "start": "classical"},
             "operator": {"_target_": "tcblran_jax.pieces.FreeOperator", "start": "classical"}}
TINY = {"train": {"seeds": 2, "epochs": 10}, "model": {"hidden": 16}, "peers": ["edmdc"],
        "run": {"log_every": 5, "checkpoint_every": 5, "checkpoint_min_s": 0}}


def _cfg(**model):
    return config_lib.to_config(TINY | {"model": TINY["model"] | model})


@pytest.fixture(scope="module")
def dataset():
    return run_lib.build_dataset(_cfg())


def _fitted(cfg, dataset, key=0):
    spec, start = run_lib.fitted_model(cfg, dataset)
    return spec, model_lib.init_params(spec, jax.random.key(key), start.data, start.fitted)


def _predict(spec, params, dataset, y0, u):
    y = model_lib.rollout(spec, params, jnp.asarray(dataset.scaler.scale(y0), jnp.float32), jnp.asarray(u, jnp.float32))
    return dataset.scaler.unscale(np.asarray(y, np.float64))


def test_with_the_learned_features_off_the_model_is_the_edmdc_peer(dataset):
    spec, params = _fitted(_cfg(**CLASSICAL), dataset)
    peer = peers.fit_edmdc(dataset.y_train, dataset.u_train, rank=2, degree=2, ridge=None)
    y0, u = dataset.eval_y[:5, 0], dataset.eval_u[:5, :40]
    expected = peers.predict(peer, y0, u)
    got = np.stack([_predict(spec, params, dataset, y0[i], u[i]) for i in range(5)])
    assert spec.latent_size == 6 and spec.lift.constant_index == 0
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def test_a_cross_validated_dictionary_is_the_peers_choice_and_its_record_rebuilds_the_spec(dataset):
    lift = {"_target_": "tcblran_jax.pieces.DictionaryLift", "learned": True}  # rank and degree: the peer's CV
    spec, _ = _fitted(_cfg(lift=lift), dataset)
    peer = peers.fit_edmdc(dataset.y_train, dataset.u_train)
    assert (spec.lift.rank, spec.lift.degree) == (peer.rank, peer.degree)
    assert spec.latent_size == spec.lift.dictionary_size() + spec.latent_dim
    record = json.loads(json.dumps(model_lib.spec_record(spec)))
    assert model_lib.spec_from_record(record) == spec


def test_monomials_are_the_peers_dictionary_in_its_order():
    z = np.random.default_rng(0).normal(size=(7, 3))
    np.testing.assert_allclose(monomials(jnp.asarray(z), 3), peers.monomial_dictionary(z, 3), rtol=1e-6)


def test_ridge_solve_is_lstsq_of_the_augmented_system():
    rng = np.random.default_rng(1)
    x, y, w = rng.normal(size=(40, 6)), rng.normal(size=(40, 3)), rng.uniform(0, 2, size=40)
    w[:5] = 0.0
    ridge = 1e-2
    got = np.asarray(ridge_solve(jnp.asarray(x), jnp.asarray(y), ridge, jnp.asarray(w)))
    scale = np.trace((x * w[:, None]).T @ x) / x.shape[1]
    augmented = np.concatenate([np.sqrt(w)[:, None] * x, np.sqrt(ridge * scale) * np.eye(6)])
    target = np.concatenate([np.sqrt(w)[:, None] * y, np.zeros((6, 3))])
    np.testing.assert_allclose(got, np.linalg.lstsq(augmented, target, rcond=None)[0], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("form", ["bilinear", "linear"])
def test_the_least_squares_operator_is_lstsq_on_the_same_latents(form):
    rng = np.random.default_rng(2)
    lift = pieces.DictionaryLift(rank=0, learned=True)
    spec = model_lib.ModelSpec(obs_dim=4, input_dim=2, latent_dim=3, lift=lift,
                               operator=pieces.LeastSquaresOperator(ridge=1e-6, form=form))
    z = np.concatenate([np.ones((60, 1)), rng.normal(size=(60, 3))], axis=1)  # the constant, then the features
    u, z_next = rng.normal(size=(60, 2)), rng.normal(size=(60, 4))
    with jax.enable_x64(True):
        fit = spec.operator.fit(spec, jnp.asarray(z), jnp.asarray(u), jnp.asarray(z_next))
    design = np.concatenate([z, (u[:, :, None] * z[:, None, :]).reshape(60, 8)] if form == "bilinear" else [z, u], axis=1)
    scale = np.trace(design.T @ design) / design.shape[1]
    w = np.linalg.lstsq(np.concatenate([design, np.sqrt(1e-6 * scale) * np.eye(design.shape[1])]),
                        np.concatenate([z_next, np.zeros((design.shape[1], 4))]), rcond=None)[0]
    predicted = np.einsum("ij,tj->ti", np.asarray(fit["A"]), z) + np.einsum("tm,mij,tj->ti", u, np.asarray(fit["B"]), z)
    expected = design @ w
    expected[:, 0] = 1.0  # the constant's row is held at e_0 whatever the fit
    np.testing.assert_allclose(predicted, expected, rtol=1e-6, atol=1e-8)


def _input_correlation_loop(y, u, y_hat, mask):
    """`pieces.InputCorrelation` as a NumPy loop over horizons, inputs and windows."""
    k_m = y_hat.shape[1] - 1
    du = u[:, :k_m] - u[:, :k_m].mean(axis=(0, 1))
    expected = []
    for k in range(1, k_m + 1):
        rows = [i for i in range(y.shape[0]) if mask[i, k]]
        total = 0.0
        for j in range(k):  # the inputs u_0 .. u_{k-1} drove the k-step error
            cov = sum(np.outer(y_hat[i, k] - y[i, k], du[i, j]) for i in rows) / max(len(rows), 1)
            total += np.sum(cov**2)
        expected.append(total)
    return 0.5 * np.mean(expected) / (np.mean(du**2) + 1e-12)


def test_the_input_correlation_term_is_a_numpy_loop():
    rng = np.random.default_rng(3)
    m_, k_m, n, m = 6, 4, 3, 2
    y, u = rng.normal(size=(m_, k_m + 1, n)), rng.normal(size=(m_, k_m, m))
    y_hat, mask = rng.normal(size=(m_, k_m + 1, n)), np.ones((m_, k_m + 1), bool)
    mask[4:, 3:] = False
    expected = _input_correlation_loop(y, u, y_hat, mask)
    term = pieces.InputCorrelation(weight=1.0)
    with jax.enable_x64(True):
        got = term(None, None, (jnp.asarray(y), jnp.asarray(u), jnp.asarray(mask)), None, jnp.asarray(y_hat))
    np.testing.assert_allclose(float(got), expected, rtol=1e-10)


def test_a_piece_is_plain_data_and_a_recorded_one_is_built_only_if_it_is_the_packages_or_allowed():
    with pytest.raises(pieces.PieceError, match=r"model.readout.start._target_: parameters are plain values"):
        pieces.build({"_target_": "tcblran_jax.pieces.LinearReadout", "start": {"_target_": "builtins.print"}},
                     pieces.Readout, "model.readout", trusted=True)
    node = {"_target_": "tcblran_jax.pieces.readouts.LinearReadout", "start": "zero"}  # the module's name too
    assert pieces.build(node, pieces.Readout, "model.readout") == pieces.LinearReadout(start="zero")
    with pytest.raises(pieces.PieceError, match=r"allow_target=\[collections.OrderedDict\]"):
        pieces.build({"_target_": "collections.OrderedDict"}, pieces.Readout, "model.readout")
    with pytest.raises(pieces.PieceError, match="gave a OrderedDict, not a Readout"):
        pieces.build({"_target_": "collections.OrderedDict"}, pieces.Readout, "model.readout", trusted=True)
    with pytest.raises(pieces.PieceError, match=r"start='nope'; allowed"):
        pieces.build({"_target_": "tcblran_jax.pieces.LinearReadout", "start": "nope"}, pieces.Readout, "r", True)


USER_LIFT = '''
import dataclasses
import jax.numpy as jnp
from tcblran_jax import pieces


@dataclasses.dataclass(frozen=True)
class RandomFeatures(pieces.Lift):
    """latent_dim fixed random cosine features of the measurement: a user's idea, outside the package."""

    def size(self, spec):
        return spec.latent_dim

    def init(self, spec, key, fitted):
        import jax
        return {"w": jax.random.normal(key, (spec.obs_dim, spec.latent_dim))}

    def __call__(self, spec, params, y):
        return jnp.cos(y @ params["w"])
'''


def test_a_users_piece_from_their_own_module_trains_and_is_loaded_only_when_allowed(tmp_path, monkeypatch):
    (tmp_path / "user_lift.py").write_text(USER_LIFT)
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = _cfg(lift={"_target_": "user_lift.RandomFeatures"},
               readout={"_target_": "tcblran_jax.pieces.LinearReadout", "start": "lstsq"})
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=5))
    results = run_lib.train_and_evaluate(cfg, str(tmp_path / "run"))
    assert results["model"]["lift"] == {"_target_": "user_lift.RandomFeatures"}
    with pytest.raises(ConfigError, match=r"allow_target=\[user_lift.RandomFeatures\]"):
        loading.load_run(str(tmp_path / "run"))
    model = loading.load_run(str(tmp_path / "run"), allowed_targets=("user_lift.RandomFeatures",))
    assert np.all(np.isfinite(model.predict(np.zeros(64), np.zeros((5, 1)))))


def test_the_least_squares_operator_trains_its_lift_through_the_fit_and_refits_on_all_the_data(tmp_path):
    cfg = _cfg(lift={"_target_": "tcblran_jax.pieces.DictionaryLift", "rank": 0},
               readout={"_target_": "tcblran_jax.pieces.LinearReadout", "start": "lstsq"},
               operator={"_target_": "tcblran_jax.pieces.LeastSquaresOperator", "ridge": 1e-3})
    dataset = run_lib.build_dataset(cfg)
    spec, start = run_lib.fitted_model(cfg, dataset)
    first = jax.tree.map(np.asarray, model_lib.init_params(spec, jax.random.fold_in(jax.random.fold_in(
        jax.random.key(0), 0), 0), start.data, start.fitted))
    run_lib.train_and_evaluate(cfg, str(tmp_path))
    model = loading.load_run(str(tmp_path))
    params = jax.tree.map(lambda a: np.asarray(a[0]), model.params)
    assert not np.allclose(params["encoder"]["net"]["dense0"]["kernel"], first["encoder"]["net"]["dense0"]["kernel"])
    y = jnp.asarray(dataset.scaler.scale(dataset.y_train), jnp.float32)
    z = np.asarray(model_lib.encode(spec, params, y), np.float64)
    u = dataset.u_train
    design = np.concatenate([z[:-1], (u[:, :, None] * z[:-1, None, :]).reshape(len(u), -1)], axis=1)
    scale = np.trace(design.T @ design) / design.shape[1]
    w = np.linalg.lstsq(np.concatenate([design, np.sqrt(1e-3 * scale) * np.eye(design.shape[1])]),
                        np.concatenate([z[1:], np.zeros((design.shape[1], z.shape[1]))]), rcond=None)[0]
    predicted = z[:-1] @ params["A"].T + np.einsum("t,ij,tj->ti", u[:, 0], params["B"][0], z[:-1])
    np.testing.assert_allclose(predicted[:, 1:], (design @ w)[:, 1:], rtol=1e-3, atol=1e-3)


def test_early_stopping_keeps_the_lowest_validation_error_never_worse_than_the_classical_start(tmp_path):
    from tcblran_jax import chunks as chunks_lib
    from tcblran_jax import trainer as trainer_lib
    from tcblran_jax import train as train_lib

    model = CLASSICAL | {"lift": CLASSICAL["lift"] | {"learned": True}, "hidden": 16}
    cfg = config_lib.to_config(TINY | {"model": model, "train": TINY["train"] | {"early_stopping": True, "lr": 0.05}})
    results = run_lib.train_and_evaluate(cfg, str(tmp_path))
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    per_epoch = np.array([row["loss/validation"] for row in rows])  # (epochs, seeds)
    dataset = run_lib.build_dataset(cfg)
    spec, start = run_lib.fitted_model(cfg, dataset)
    step = run_lib.step_config(cfg, dataset, spec)
    plan = trainer_lib.plan(cfg, step, "")
    initial = trainer_lib.fresh_state(cfg, step, start, chunks_lib.device_stop_windows(dataset, plan)).best.error
    kept, epochs = (np.asarray(results["early_stopping"][k]) for k in ("validation_error", "epoch"))
    candidates = np.concatenate([initial[None], per_epoch])  # epoch 0 is the classical start
    np.testing.assert_allclose(kept, candidates.min(axis=0), rtol=1e-6)
    np.testing.assert_array_equal(epochs, candidates.argmin(axis=0))
    assert np.all(kept <= initial)
    loaded = loading.load_run(str(tmp_path))  # the run keeps, saves and scores the chosen parameters
    first = jax.tree.map(lambda a: a[0], loaded.params)
    stop = jax.tree.map(jnp.asarray, chunks_lib.device_stop_windows(dataset, plan))
    np.testing.assert_allclose(float(train_lib.validation_error(step, first, stop)), kept[0], rtol=1e-5)


def test_early_stopping_on_input_correlation_adds_the_held_out_errors_cross_correlation_with_the_inputs():
    from tcblran_jax import chunks as chunks_lib
    from tcblran_jax import trainer as trainer_lib
    from tcblran_jax import train as train_lib

    train = TINY["train"] | {"early_stopping": True, "stop_on": "input_correlation"}
    cfg = config_lib.to_config(TINY | {"model": CLASSICAL | {"k_m": 4}, "train": train})
    dataset = run_lib.build_dataset(cfg)
    spec, start = run_lib.fitted_model(cfg, dataset)
    step = run_lib.step_config(cfg, dataset, spec)
    stop_np = chunks_lib.device_stop_windows(dataset, trainer_lib.plan(cfg, step, ""))
    stop = jax.tree.map(jnp.asarray, stop_np)
    params = jax.tree.map(lambda a: a[0], trainer_lib.fresh_state(cfg, step, start, stop).params)
    z = model_lib.latent_rollout(spec, params, model_lib.encode(spec, params, stop[0][:, 0]), stop[1][:, :4])
    y_hat = np.asarray(model_lib.decode(spec, params, z), np.float64)
    plain = float(train_lib.validation_error(dataclasses.replace(step, stop_on="prediction"), params, stop))
    y, u, mask = (np.asarray(a) for a in stop_np)
    expected = plain + _input_correlation_loop(y.astype(np.float64), u.astype(np.float64), y_hat, mask)
    np.testing.assert_allclose(float(train_lib.validation_error(step, params, stop)), expected, rtol=1e-4)
    with pytest.raises(config_lib.ConfigError, match="stop_on"):
        config_lib.to_config(TINY | {"train": TINY["train"] | {"stop_on": "control"}})
    with pytest.raises(config_lib.ConfigError, match="set train.early_stopping=true"):
        config_lib.validate(config_lib.to_config(TINY | {"train": TINY["train"] | {"stop_on": "input_correlation"}}))


def test_an_optax_optimiser_by_name_is_the_one_the_step_uses(dataset):
    cfg = config_lib.to_config(TINY | {"train": TINY["train"] | {"grad_clip": 1e9, "decay_epochs": [], "optimizer": {
        "_target_": "tcblran_jax.pieces.Optax", "name": "sgd", "options": {"momentum": 0.9}}}})
    step = run_lib.step_config(cfg, dataset)
    assert step.method == pieces.Optax(name="sgd", options=(("momentum", 0.9),))
    grads = {"w": jnp.array([1.0, -2.0])}
    reference = optax.sgd(0.01, momentum=0.9)
    ours, theirs = step.optimizer.init(grads), reference.init(grads)
    for _ in range(3):
        mine, ours = step.optimizer.update(grads, ours, grads)
        expected, theirs = reference.update(grads, theirs, grads)
        np.testing.assert_allclose(mine["w"], expected["w"], rtol=1e-6)
    with pytest.raises(ConfigError, match="name='nope' is not an optax optimiser"):
        run_lib.step_config(config_lib.to_config(TINY | {"train": {"optimizer": {
            "_target_": "tcblran_jax.pieces.Optax", "name": "nope"}}}), dataset)


def test_the_least_squares_fit_stored_once_per_epoch_is_the_one_stored_after_every_step(tmp_path, monkeypatch):
    """`stores_fit`: the fit `project` stores only after an epoch's last step (the loss refits on
    every batch) leaves every epoch's parameters, validation error and kept epoch bit for bit."""
    model = {"lift": {"_target_": "tcblran_jax.pieces.DictionaryLift", "rank": 2, "degree": 2},
             "readout": {"_target_": "tcblran_jax.pieces.LinearReadout", "start": "lstsq"},
             "operator": {"_target_": "tcblran_jax.pieces.LeastSquaresOperator", "ridge": 1e-3}, "hidden": 16}
    cfg = config_lib.to_config(TINY | {"model": model, "train": TINY["train"] | {"early_stopping": True, "batch_size": 8}})
    runs = {}
    for every_step in (False, True):
        monkeypatch.setattr(pieces.LeastSquaresOperator, "stores_fit", not every_step)
        jax.clear_caches()  # the compiled chunks are keyed by the config, which the attribute is not part of
        out = tmp_path / str(every_step)
        results = run_lib.train_and_evaluate(cfg, str(out))
        runs[every_step] = (results["early_stopping"], (out / "metrics.jsonl").read_text(),
                            jax.tree.map(np.asarray, loading.load_run(str(out)).params))
    assert runs[False][:2] == runs[True][:2]
    jax.tree.map(np.testing.assert_array_equal, runs[False][2], runs[True][2])
