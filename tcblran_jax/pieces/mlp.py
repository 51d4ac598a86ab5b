"""The multilayer perceptron of the paper's encoder and decoder (Flax Linen, only called through `apply`)."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp


def torch_uniform(fan_in: int):
    """PyTorch's default `nn.Linear` init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), for kernel and bias."""
    bound = 1.0 / math.sqrt(fan_in)
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)


class MLP(nn.Module):
    """`in -> hidden (tanh) x depth -> out (linear)`."""

    in_dim: int
    hidden: int
    depth: int
    out_dim: int

    @nn.compact
    def __call__(self, x):
        widths = [self.hidden] * self.depth + [self.out_dim]
        fan_in = self.in_dim
        for i, width in enumerate(widths):
            init = torch_uniform(fan_in)
            x = nn.Dense(width, kernel_init=init, bias_init=init, name=f"dense{i}")(x)
            if i < self.depth:
                x = jnp.tanh(x)
            fan_in = width
        return x

    def init_params(self, key):
        return self.init(key, jnp.zeros((self.in_dim,)))["params"]

    def run(self, params, x):
        return self.apply({"params": params}, x)
