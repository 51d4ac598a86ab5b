"""Data that excites the input (system.signal, system.hold): the waveforms, and a training excitation
that leaves the test set as it is."""

import jax
import numpy as np
import pytest

from tcblran_jax import config as config_lib
from tcblran_jax import run as run_lib
from tcblran_jax.systems import MULTISINE_COMPONENTS, random_control


def test_prbs_is_binary_and_held_and_the_multisine_peaks_at_u_max_with_its_components():
    key = jax.random.key(3)
    prbs = np.asarray(random_control(key, 100, 2, u_max=0.4, hold=5, signal="prbs"))
    np.testing.assert_allclose(np.unique(prbs), [-0.4, 0.4], rtol=1e-6)
    assert np.all(prbs.reshape(20, 5, 2) == prbs.reshape(20, 5, 2)[:, :1])  # each level held 5 intervals
    wave = np.asarray(random_control(key, 512, 1, u_max=0.3, signal="multisine"))[:, 0]
    assert np.max(np.abs(wave)) == pytest.approx(0.3, rel=1e-6)
    spectrum = np.abs(np.fft.rfft(wave))
    assert np.sum(spectrum > 0.1 * spectrum.max()) >= MULTISINE_COMPONENTS - 2  # the components, not one tone
    with pytest.raises(ValueError, match="signal='chirp'"):
        random_control(key, 10, 1, u_max=1.0, signal="chirp")


def test_another_training_excitation_changes_the_training_data_not_the_test_set():
    base = {"train": {"seeds": 1}, "system": {"n_train": 64}, "peers": []}
    uniform = run_lib.build_dataset(config_lib.to_config(base))
    prbs = run_lib.build_dataset(config_lib.to_config(base | {"system": {"n_train": 64, "signal": "prbs"}}))
    np.testing.assert_array_equal(prbs.eval_y, uniform.eval_y)
    np.testing.assert_array_equal(prbs.eval_u, uniform.eval_u)
    np.testing.assert_allclose(np.unique(prbs.u_train), [-0.15, 0.15], rtol=1e-6)
    assert prbs.y_train.shape == uniform.y_train.shape
    np.testing.assert_allclose(prbs.y_train[0], uniform.y_train[0])  # the same initial state, x0
    assert not np.allclose(prbs.y_train, uniform.y_train)


@pytest.mark.parametrize("signal", ["uniform", "prbs", "multisine"])
def test_the_inputs_are_the_same_bits_with_x64_on(signal):
    """A process with x64 on (a control study, a user's session) must rebuild the inputs a run
    trained on: before, the uniform levels and the multisine's phases were drawn in float64 there."""
    draw = lambda: np.asarray(random_control(jax.random.key(5), 40, 2, u_max=0.7, hold=3, signal=signal))  # noqa: E731
    plain = draw()
    with jax.enable_x64(True):
        wide = draw()
    assert plain.dtype == wide.dtype == np.float32
    np.testing.assert_array_equal(plain, wide)
