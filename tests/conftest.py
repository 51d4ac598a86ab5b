"""Shared fixtures: strict JAX shape semantics, a PRNG key, and Hydra composition into a typed Config."""

from __future__ import annotations

import jax
import pytest

from experiments import CONF_DIR  # the one config tree (as every command, this sets XLA's host devices)

# Implicit rank promotion hides shape bugs (an (N,) array silently broadcast against (N, 1)).
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def key():
    return jax.random.key(0)


@pytest.fixture(scope="session")
def compose_raw():
    """`compose_raw(overrides)` -> the composed Hydra `DictConfig` (no typing, no validation)."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tcblran_jax import config as config_lib

    config_lib.register()

    def _compose(overrides=()):
        GlobalHydra.instance().clear()
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides))

    yield _compose
    GlobalHydra.instance().clear()


@pytest.fixture(scope="session")
def compose(compose_raw):
    """`compose(overrides)` -> a typed `tcblran_jax.config.Config` (not yet validated)."""
    from tcblran_jax import config as config_lib

    def _compose(overrides=()):
        return config_lib.to_config(compose_raw(overrides))

    return _compose
