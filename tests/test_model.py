"""Model: the bilinear rollout against explicit matrix products, the expm option, init, and shapes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from tcblran_jax.model import (ModelSpec, decode, encode, init_params, latent_rollout, latent_sensitivities, latent_step,
                               rollout, step_matrix)


def _np_mlp(layers, x, depth):
    """Dense layers `x @ kernel + bias`, tanh on the hidden ones, in float64 NumPy."""
    x = np.asarray(x, np.float64)
    for i in range(depth + 1):
        x = x @ np.asarray(layers[f"dense{i}"]["kernel"], np.float64) + np.asarray(layers[f"dense{i}"]["bias"], np.float64)
        if i < depth:
            x = np.tanh(x)
    return x


def _random_mlp(rng, dims):
    return {f"dense{i}": {"kernel": jnp.asarray(rng.uniform(-1, 1, (a, b)) / np.sqrt(a), jnp.float32),
                          "bias": jnp.asarray(rng.uniform(-0.3, 0.3, (b,)), jnp.float32)}
            for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))}


def _params(spec, seed=0, b_scale=0.3):
    """A random parameter pytree of the model's layout (init_params is tested on its own), with B large
    enough that its contribution is visible."""
    rng = np.random.default_rng(seed)
    hid = [spec.hidden] * spec.depth
    n_l = spec.latent_dim
    return {
        "encoder": _random_mlp(rng, [spec.obs_dim, *hid, n_l]),
        "decoder": _random_mlp(rng, [n_l, *hid, spec.obs_dim]),
        "A": jnp.asarray(np.linalg.qr(rng.normal(size=(n_l, n_l)))[0] * 0.95, jnp.float32),
        "B": jnp.asarray(b_scale * rng.normal(size=(spec.input_dim, n_l, n_l)), jnp.float32),
    }


def _np_step(params, u_k):
    a = np.asarray(params["A"], np.float64)
    b = np.asarray(params["B"], np.float64)
    mat = a.copy()
    for i in range(b.shape[0]):
        mat = mat + b[i] * u_k[i]
    return mat


def _spec(m, discretization="euler", **kw):
    return ModelSpec(obs_dim=5, input_dim=m, latent_dim=4, hidden=8, depth=2, discretization=discretization, **kw)


@pytest.mark.parametrize("m", [1, 2])
def test_rollout_is_the_product_of_step_matrices(m):
    spec = _spec(m)
    params = _params(spec)
    rng = np.random.default_rng(m)
    k_steps = 7
    y0 = rng.uniform(-1, 1, size=(3, 5)).astype(np.float32)
    u = rng.uniform(-1, 1, size=(3, k_steps, m)).astype(np.float32)
    out = np.asarray(rollout(spec, params, jnp.asarray(y0), jnp.asarray(u)))
    assert out.shape == (3, k_steps + 1, 5)
    zl = np.asarray(latent_rollout(spec, params, encode(spec, params, jnp.asarray(y0)), jnp.asarray(u)))
    assert zl.shape == (3, k_steps + 1, 4)
    for b in range(3):
        z = _np_mlp(params["encoder"], y0[b], 2)
        zs = [z]
        for k in range(k_steps):
            z = _np_step(params, u[b, k]) @ z  # z_{k+1} = (A + sum_i B_i u_{i,k}) z_k
            zs.append(z)
        ref = _np_mlp(params["decoder"], np.stack(zs), 2)
        np.testing.assert_allclose(out[b], ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(zl[b], np.stack(zs), rtol=1e-5, atol=1e-5)  # index 0 is z0
    # the B terms matter: with u = 0 the rollout differs
    out0 = np.asarray(rollout(spec, params, jnp.asarray(y0), jnp.zeros_like(jnp.asarray(u))))
    assert np.max(np.abs(out0 - out)) > 1e-3


@pytest.mark.parametrize("m", [1, 2])
def test_step_matrix_and_latent_step_euler(m):
    spec = _spec(m)
    params = _params(spec, seed=3)
    rng = np.random.default_rng(10 + m)
    u = rng.normal(size=(3, m)).astype(np.float32)
    z = rng.normal(size=(3, 4)).astype(np.float32)
    zn = np.asarray(latent_step(spec, params, jnp.asarray(z), jnp.asarray(u)))  # a batch of latents
    assert zn.shape == (3, 4)
    for i in range(3):
        ref = _np_step(params, u[i])
        mat = np.asarray(step_matrix(spec, params, jnp.asarray(u[i])))
        assert mat.shape == (4, 4)
        np.testing.assert_allclose(mat, ref, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(zn[i], ref @ z[i], rtol=1e-5, atol=1e-5)


def test_the_rollout_forms_the_stacked_operators_once_outside_its_loop():
    """The scan's body multiplies by `[A; B_i]` formed before the loop: formed inside it, XLA on CPU
    re-forms it on every step (an MPC plan's predicted states took 6x as long)."""
    spec = _spec(2)
    params = _params(spec)
    for inference in (False, True):
        jaxpr = jax.make_jaxpr(lambda z, u: latent_rollout(spec, params, z, u, inference=inference))(
            jnp.zeros(4), jnp.zeros((7, 2)))
        (scan,) = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
        stacked = (3, 4, 4)
        outside = [e for e in jaxpr.eqns if e.primitive.name == "concatenate" and e.outvars[0].aval.shape == stacked]
        inside = [e for e in scan.params["jaxpr"].eqns if e.primitive.name == "concatenate"
                  and e.outvars[0].aval.shape == stacked]
        assert len(outside) == 1 and not inside


@pytest.mark.parametrize("shape", [(), (3,)])
def test_the_inference_rollout_is_the_training_rollout_bit_for_bit(shape):
    """`inference=True` only lays the operators out for the CPU's matmul: the states and their
    Jacobian with respect to the inputs (what the MPC uses) are the same bits."""
    spec = ModelSpec(obs_dim=5, input_dim=2, latent_dim=40, hidden=8, depth=2)
    params = _params(spec, seed=5, b_scale=0.05)
    rng = np.random.default_rng(1)
    z0 = jnp.asarray(rng.normal(size=(*shape, 40)), jnp.float32)
    u = jnp.asarray(rng.uniform(-1, 1, size=(*shape, 9, 2)), jnp.float32)

    def states_and_jacobian(inference):
        roll = jax.jit(lambda u: latent_rollout(spec, params, z0, u, inference=inference))
        return roll(u), jax.jacfwd(roll)(u)

    reference, fast = states_and_jacobian(False), states_and_jacobian(True)
    for a, b in zip(reference, fast):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.max(jnp.abs(reference[1]))) > 1e-3  # the inputs move the states


@pytest.mark.parametrize("m", [1, 2])
def test_latent_sensitivities_are_the_products_of_the_step_matrices(m):
    """`latent_sensitivities` (the MPC's Jacobian) against the closed form in float64 NumPy:
    `dz_k / du_{j,i} = M(u_{k-1}) ... M(u_{j+1}) B_i z_j` for `j < k`, zero for `j >= k`; its
    states are the inference rollout's, bit for bit."""
    spec = ModelSpec(obs_dim=5, input_dim=m, latent_dim=30, hidden=8, depth=2)
    params = _params(spec, seed=m, b_scale=0.05)
    rng = np.random.default_rng(m)
    z0 = jnp.asarray(rng.normal(size=30), jnp.float32)
    u = jnp.asarray(rng.uniform(-1, 1, size=(9, m)), jnp.float32)
    z, dz = latent_sensitivities(spec, params, z0, u)
    np.testing.assert_array_equal(np.asarray(z), np.asarray(latent_rollout(spec, params, z0, u, inference=True)))
    a, b, u64 = (np.asarray(x, np.float64) for x in (params["A"], params["B"], u))
    mats = [a + np.einsum("i,ijk->jk", u64[k], b) for k in range(9)]
    zs = [np.asarray(z0, np.float64)]
    for mat in mats:
        zs.append(mat @ zs[-1])
    expected = np.zeros((10, 30, 9, m))
    for j in range(9):
        for i in range(m):
            t = b[i] @ zs[j]
            for k in range(j + 1, 10):
                expected[k, :, j, i] = t
                t = mats[k] @ t if k < 9 else t
    np.testing.assert_allclose(np.asarray(dz), expected, rtol=1e-4, atol=1e-5 * np.abs(expected).max())
    assert np.abs(expected).max() > 1e-2  # the inputs move the states


def test_latent_sensitivities_of_the_expm_step_are_its_central_differences():
    """The expm discretisation's sensitivities (`jax.jacfwd` there) against central differences of
    the rollout in float64."""
    spec = _spec(2, "expm")
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), _params(spec, seed=3))
        z0, u = jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.uniform(-1, 1, size=(5, 2)))
        z, dz = latent_sensitivities(spec, params, z0, u)
        np.testing.assert_array_equal(np.asarray(z), np.asarray(latent_rollout(spec, params, z0, u, inference=True)))
        h, fd = 1e-6, np.zeros((6, 4, 5, 2))
        for j in range(5):
            for i in range(2):
                e = jnp.zeros_like(u).at[j, i].set(h)
                fd[:, :, j, i] = (np.asarray(latent_rollout(spec, params, z0, u + e))
                                  - np.asarray(latent_rollout(spec, params, z0, u - e))) / (2 * h)
    np.testing.assert_allclose(np.asarray(dz), fd, rtol=1e-6, atol=1e-8)
    assert np.abs(fd).max() > 1e-2


@pytest.mark.parametrize("discretization", ["euler", "expm"])
def test_step_matrix_accepts_batched_inputs(discretization):
    """`step_matrix(u (..., m))` -> `(..., N_l, N_l)` as documented, with no implicit rank promotion;
    the expm latent step of a batch (what the training loss does) goes through it."""
    spec = _spec(2, discretization)
    params = _params(spec, seed=4)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(3, 2)).astype(np.float32)
    z = rng.normal(size=(3, 4)).astype(np.float32)
    mats = np.asarray(step_matrix(spec, params, jnp.asarray(u)))
    assert mats.shape == (3, 4, 4)
    zn = np.asarray(latent_step(spec, params, jnp.asarray(z), jnp.asarray(u)))
    for i in range(3):
        ref = _np_step(params, u[i])
        if discretization == "expm":
            ref = scipy.linalg.expm(ref * spec.dt)
        np.testing.assert_allclose(mats[i], ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(zn[i], ref @ z[i], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("m", [1, 2])
def test_expm_step_matrix_matches_scipy(m):
    dt = 0.1
    spec = _spec(m, "expm", dt=dt)
    params = _params(spec, seed=5, b_scale=1.0)
    # a generator with some size, so that expm differs clearly from I + dt G
    params["A"] = 2.0 * jax.random.normal(jax.random.key(6), (4, 4))
    rng = np.random.default_rng(m)
    u = rng.uniform(-1, 1, size=(3, m)).astype(np.float32)
    for i in range(3):
        gen = _np_step(params, u[i])
        ref = scipy.linalg.expm(gen * dt)
        mat = np.asarray(step_matrix(spec, params, jnp.asarray(u[i])))
        assert mat.shape == (4, 4)
        np.testing.assert_allclose(mat, ref, rtol=1e-5, atol=1e-5)
        assert np.max(np.abs(ref - (np.eye(4) + dt * gen))) > 1e-3
    # an (unbatched) rollout uses these matrices, step after step
    z0 = rng.normal(size=(4,)).astype(np.float32)
    us = rng.uniform(-1, 1, size=(6, m)).astype(np.float32)
    zs = np.asarray(latent_rollout(spec, params, jnp.asarray(z0), jnp.asarray(us)))
    z = z0.astype(np.float64)
    for k in range(6):
        z = scipy.linalg.expm(_np_step(params, us[k]) * dt) @ z
        np.testing.assert_allclose(zs[k + 1], z, rtol=1e-4, atol=1e-5)


# ------------------------------------------------- init (one architecture, eager, so primitives are shared)

INIT_SPEC = dict(obs_dim=64, latent_dim=12, hidden=16, depth=2)


def test_a_init_is_scaled_orthogonal():
    spec = ModelSpec(input_dim=1, **INIT_SPEC)
    a_seen = []
    for seed in range(2):
        params = init_params(spec, jax.random.key(seed))
        a = np.asarray(params["A"], np.float64)
        assert a.shape == (12, 12)
        np.testing.assert_allclose(a @ a.T, 0.99**2 * np.eye(12), atol=1e-5)
        np.testing.assert_allclose(a.T @ a, 0.99**2 * np.eye(12), atol=1e-5)
        np.testing.assert_allclose(np.abs(np.linalg.eigvals(a)), 0.99, atol=1e-5)
        b = np.asarray(params["B"])
        assert b.shape == (1, 12, 12)
        assert 0.005 < b.std() < 0.02  # small: b_init_std = 0.01
        a_seen.append(a)
    assert np.max(np.abs(a_seen[0] - a_seen[1])) > 0.1  # a fresh draw per key


def test_expm_init_has_the_euler_first_order_step():
    dt = 0.1
    spec = ModelSpec(input_dim=1, discretization="expm", dt=dt, **INIT_SPEC)
    params = init_params(spec, jax.random.key(0))
    euler = init_params(ModelSpec(input_dim=1, **INIT_SPEC), jax.random.key(0))
    first_order = np.eye(12) + dt * np.asarray(params["A"], np.float64)
    np.testing.assert_allclose(first_order @ first_order.T, 0.99**2 * np.eye(12), atol=1e-5)
    np.testing.assert_allclose(first_order, np.asarray(euler["A"]), atol=1e-5)
    np.testing.assert_allclose(dt * np.asarray(params["B"]), np.asarray(euler["B"]), atol=1e-7)


def test_bad_discretization_rejected():
    with pytest.raises(ValueError, match="discretization"):
        ModelSpec(obs_dim=4, input_dim=1, discretization="rk4")


def test_init_shapes_bounds_and_independent_mlp():
    spec = ModelSpec(input_dim=2, **INIT_SPEC)
    params = init_params(spec, jax.random.key(0))
    # parameter shapes: 64 -> h -> h -> 12 and 12 -> h -> h -> 64
    enc, dec = params["encoder"], params["decoder"]
    assert [enc[f"dense{i}"]["kernel"].shape for i in range(3)] == [(64, 16), (16, 16), (16, 12)]
    assert [dec[f"dense{i}"]["kernel"].shape for i in range(3)] == [(12, 16), (16, 16), (16, 64)]
    assert params["B"].shape == (2, 12, 12)
    # PyTorch's default Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for kernel and bias
    for layers, fans in ((enc, (64, 16, 16)), (dec, (12, 16, 16))):
        for i, fan in enumerate(fans):
            for leaf in ("kernel", "bias"):
                w = np.abs(np.asarray(layers[f"dense{i}"][leaf]))
                assert w.max() <= 1 / np.sqrt(fan) and w.max() > 0.7 / np.sqrt(fan)
    y = jax.random.uniform(jax.random.key(1), (5, 3, 64), minval=-1, maxval=1)
    z = encode(spec, params, y)
    assert z.shape == (5, 3, 12)
    np.testing.assert_allclose(np.asarray(z), _np_mlp(enc, np.asarray(y), 2), rtol=1e-5, atol=1e-5)
    yy = decode(spec, params, z)
    assert yy.shape == (5, 3, 64)
    np.testing.assert_allclose(np.asarray(yy), _np_mlp(dec, np.asarray(z), 2), rtol=1e-5, atol=1e-5)
    assert encode(spec, params, y[0, 0]).shape == (12,)
    u = jnp.zeros((5, 9, 2))
    out = rollout(spec, params, y[:, 0], u)
    assert out.shape == (5, 10, 64)
    assert latent_rollout(spec, params, z[:, 0], u).shape == (5, 10, 12)
    assert rollout(spec, params, y[0, 0], u[0]).shape == (10, 64)
    # index 0 of the rollout is the reconstruction of y0
    np.testing.assert_allclose(np.asarray(out[:, 0]), np.asarray(yy[:, 0]), rtol=1e-6, atol=1e-6)


def test_pure_functions_jit_and_vmap_over_params():
    spec = _spec(1)
    p0, p1 = _params(spec, seed=0), _params(spec, seed=1)
    ps = jax.tree.map(lambda a, b: jnp.stack([a, b]), p0, p1)
    y0 = jnp.full((5,), 0.3)
    u = jnp.full((6, 1), 0.1)
    batched = jax.jit(jax.vmap(lambda p: rollout(spec, p, y0, u)))(ps)
    for s, p in enumerate((p0, p1)):
        single = rollout(spec, p, y0, u)
        np.testing.assert_allclose(np.asarray(batched[s]), np.asarray(single), rtol=1e-5, atol=1e-6)
    assert np.max(np.abs(np.asarray(batched[0] - batched[1]))) > 1e-4
