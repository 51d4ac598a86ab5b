"""The tcBLRAN train step in PyTorch, S seeds batched with `bmm`: what the JAX step is compared with.

A standalone script (numpy and torch only, the `[bench]` extra), run by the benchmark in the
Python given by `torch_python=` so that torch never enters the library's environment. That Python
need not have Hydra, so this one script parses its flags with argparse:

    python tcblran_bench/torch_step.py --seeds 1,10 [--obs-dim 64 --hidden 128 ...]

One step is the train step of docs/method.md §7 on one batch of M windows: encode the first
sample, roll the bilinear latent model `z' = A z + sum_i u_i B_i z` over K steps, decode every
latent, identity + forward + temporal-consistency loss (offset 1, weight `--gamma-tc`), backward,
per-seed global-norm clipping, AdamW. Prints JSON: the median ms/step for each seed count.
"""

import argparse
import json
import statistics
import time

import numpy as np
import torch


def mlp_params(sizes, seeds, rng):
    """Stacked `(S, in, out)` weights (PyTorch's default uniform init) and `(S, 1, out)` biases."""
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / np.sqrt(fan_in)
        w = torch.tensor(rng.uniform(-bound, bound, (seeds, fan_in, fan_out)), dtype=torch.float32)
        b = torch.tensor(rng.uniform(-bound, bound, (seeds, 1, fan_out)), dtype=torch.float32)
        layers.append((torch.nn.Parameter(w), torch.nn.Parameter(b)))
    return layers


def mlp(layers, x):
    """`x (S, N, in)` through tanh layers, the last linear."""
    for i, (w, b) in enumerate(layers):
        x = torch.baddbmm(b, x, w)
        if i < len(layers) - 1:
            x = torch.tanh(x)
    return x


def loss(enc, dec, a, b, y, u, gamma_tc):
    """Per-seed loss `(S,)` for windows `y (S, M, K+1, n)` and inputs `u (S, M, K, m)`."""
    seeds, num, horizon, n = y.shape[0], y.shape[1], y.shape[2] - 1, y.shape[3]
    z = mlp(enc, y[:, :, 0])  # (S, M, N_l)
    latents = [z]
    a_t, b_t = a.transpose(1, 2), [b[:, i].transpose(1, 2) for i in range(b.shape[1])]
    for k in range(horizon):
        z = torch.bmm(z, a_t) + sum(u[:, :, k, i, None] * torch.bmm(z, b_i) for i, b_i in enumerate(b_t))
        latents.append(z)
    traj = torch.stack(latents, 2)  # (S, M, K+1, N_l)
    y_hat = mlp(dec, traj.flatten(1, 2)).view(seeds, num, horizon + 1, n)
    err = ((y_hat - y) ** 2).sum(-1)  # (S, M, K+1)
    l_id = 0.5 * err[:, :, 0].mean(1)
    l_fwd = 0.5 * err[:, :, 1:].mean((1, 2))
    l_tc = 0.5 * ((traj[:, 1:, 1] - traj[:, :-1, 2]) ** 2).sum(-1).mean(1)  # z_p^(1) vs z_{p-1}^(2)
    return l_id + l_fwd + gamma_tc * l_tc


def step_ms(args, seeds: int) -> float:
    """The median wall milliseconds of one train step of `seeds` seeds."""
    rng = np.random.default_rng(0)
    n, h, n_l, m, num, horizon = args.obs_dim, args.hidden, args.latent_dim, args.input_dim, args.batch, args.horizon
    enc = mlp_params([n] + [h] * args.depth + [n_l], seeds, rng)
    dec = mlp_params([n_l] + [h] * args.depth + [n], seeds, rng)
    a = torch.nn.Parameter(torch.tensor(np.stack([0.99 * np.eye(n_l)] * seeds), dtype=torch.float32))
    b = torch.nn.Parameter(torch.tensor(0.01 * rng.standard_normal((seeds, m, n_l, n_l)), dtype=torch.float32))
    params = [p for layer in enc + dec for p in layer] + [a, b]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    batches = [(torch.tensor(rng.uniform(-1, 1, (seeds, num, horizon + 1, n)), dtype=torch.float32),
                torch.tensor(rng.uniform(-1, 1, (seeds, num, horizon, m)), dtype=torch.float32)) for _ in range(8)]
    times = []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        y, u = batches[i % len(batches)]
        loss(enc, dec, a, b, y, u, args.gamma_tc).sum().backward()
        norms = torch.sqrt(sum((p.grad.reshape(seeds, -1) ** 2).sum(1) for p in params))  # per seed
        scale = torch.clamp(args.grad_clip / (norms + 1e-6), max=1.0)
        for p in params:
            p.grad.mul_(scale.view(seeds, *([1] * (p.dim() - 1))))
        opt.step()
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add = parser.add_argument
    add("--seeds", default="1,10", help="comma list of seed counts")
    for name, default in (("obs-dim", 64), ("hidden", 128), ("depth", 2), ("latent-dim", 12), ("input-dim", 1),
                          ("batch", 32), ("horizon", 12), ("steps", 300), ("warmup", 20)):
        add(f"--{name}", type=int, default=default)
    for name, default in (("lr", 1e-2), ("weight-decay", 0.1), ("grad-clip", 0.05), ("gamma-tc", 2.0)):
        add(f"--{name}", type=float, default=default)
    args = parser.parse_args()
    out = {"torch": torch.__version__, "threads": torch.get_num_threads(), "args": vars(args)}
    out["ms_per_step"] = {s: step_ms(args, int(s)) for s in args.seeds.split(",")}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
