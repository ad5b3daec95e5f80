"""Benchmark of the dynamics stage (prints JSON).

Thesis-size PropNet (491,003 parameters) on a 37-node (34 object + 3 fingertip), 160-edge graph:
training step at batch 1 (as training runs it: a jitted ``lax.scan`` over 64 steps, per step; and
one jitted call per step) and batch 32 (concatenated graphs), forward pass, an 800-frame rollout
as one ``lax.scan`` and as a Python loop of jitted steps (the model sees the object edges plus the
active contact candidates, up to ``rollout_contact_capacity``), 16 rollouts at once with
``jax.vmap``, and the same batch-1 training step in PyTorch (CPU, straightforward DPI-Net-style code
with ``index_add_``) where torch is installed (null otherwise). Medians of repeats after warm-up.
The ``*_bf16`` keys repeat the training step, forward pass and scan rollout with bfloat16 operands
in the products (``ModelConfig(matmul_dtype="bfloat16")``), with their speedups over float32, and
``bf16_train_float32_products``: products of the bfloat16 training step that XLA runs in float32
(0 when the backward's products stay bfloat16). ``forward_mflop`` / ``train_step_mflop`` (XLA's
cost analysis of the forward pass and of forward + backward) with the achieved ``*_gflops_b1``, and
``largest_product_gflops`` (the step's largest product, [160, 300] @ [300, 300], timed alone) put
the times against what the machine's products reach. The ``relational_*`` keys time the
relational model (``ModelConfig.relational()``) as its training runs it and its 800-frame scan
rollout, with their ratios to PropNet's (``relational_train_step_over_propnet_b1``,
``relational_rollout_over_propnet_800``), measured in the same run; the ``relational_preset_*``
keys the same for the thesis preset's relational model (rest inputs, rollouts calibrated at rest,
its training step at batch 1 and at the preset's batch 8, single-step and on 3-step unrolls; at
batch 8 also per sample over PropNet's batch-1 step, the batch Section 4.4 trains it at).

    python experiments/bench_dynamics.py [--repeats 5] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics import data as D
from deformjax.dynamics import graph as G
from deformjax.dynamics import models

N_OBJ, N_EDGES = 34, 160


_CPU_MS: dict[int, float] = {}


def _median_ms(fn, repeats: int, inner: int = 1) -> float:
    """Median wall-clock ms of ``fn`` (after a warm-up call that compiles); the median process CPU
    ms (all threads) is kept in ``_CPU_MS[id(fn)]``: less sensitive to other users of the cores."""
    jax.block_until_ready(fn())
    times, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(inner):
            out = fn()
        jax.block_until_ready(out)
        times.append((time.perf_counter() - t0) / inner * 1e3)
        cpu.append((time.process_time() - c0) / inner * 1e3)
    _CPU_MS[id(fn)] = statistics.median(cpu)
    return statistics.median(times)


def _float32_products(hlo_text: str) -> int:
    """Matrix products with float32 operands in compiled HLO text. For the bfloat16 training step it
    should be 0: XLA:CPU silently runs a bfloat16 product in float32 when it cannot hand it to its
    bfloat16 kernels (see models._mm_bf16)."""
    n = 0
    for m in re.finditer(r"\n%\S+ \(([^)]*)\) -> \S+ \{\n((?:.*\n)*?)\}", hlo_text):
        if " dot(" in m.group(2) and "f32[" in m.group(1) and "bf16[" not in m.group(1):
            n += m.group(2).count(" dot(")
    return n


def _xla_flops(jitted, *args) -> float:
    """Floating-point operations of a jitted function's compiled HLO (XLA's cost analysis)."""
    cost = jitted.lower(*args).compile().cost_analysis()
    return float((cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"])


def _graph(rng, n=N_OBJ + 3, e=N_EDGES, f=23):
    return G.Graph(
        jnp.asarray(rng.random((n, f)), jnp.float32),
        jnp.asarray(rng.integers(0, n, e), jnp.int32),
        jnp.asarray(rng.integers(0, n, e), jnp.int32),
        jnp.ones(n, bool),
        jnp.ones(e, bool),
    )


def bench_jax(repeats: int, quick: bool) -> dict:
    from deformjax.dynamics import training as T

    cfg = models.ModelConfig.thesis("propnet")
    tcfg = T.TrainConfig()
    state = T.init_state(cfg, tcfg)
    params, opt_state = state.params, state.opt_state
    rng = np.random.default_rng(0)
    n = N_OBJ + 3
    norm = G.Normalisation(jnp.zeros(23), jnp.ones(23), jnp.zeros(3), jnp.ones(3))  # timing only
    layout = G.GraphLayout(num_object=N_OBJ)  # the thesis' 3 fingertips, D = 3, H = 5
    chunk = T.make_train_chunk(cfg, tcfg, layout, 1 / 30)

    def batches(K, B):
        gs = [_graph(rng) for _ in range(K * B)]
        g = jax.tree.map(lambda *x: jnp.stack(x).reshape(K, 1, B, *x[0].shape), *gs)
        y = jnp.asarray(rng.normal(size=(K, 1, B, n, 3)), jnp.float32)
        m = jnp.broadcast_to(jnp.arange(n) < N_OBJ, (K, 1, B, n))
        return T.Batch(g, y, m)

    def run(K, B):
        b = batches(K, B)
        active = np.ones(K, bool)
        return lambda: chunk(
            params, opt_state, np.float32(1), norm, b, active, np.int32(1), np.int32(0)
        )[2]

    K = 64
    gs = [_graph(rng) for _ in range(2)]
    out = {"params": models.num_params(params)}
    # as training runs it: one jitted lax.scan over K optimizer steps (masked MSE, normalisation,
    # Adam)
    f = run(K, 1)
    out["train_step_ms_b1"] = _median_ms(f, repeats) / K
    out["train_step_cpu_ms_b1"] = _CPU_MS[id(f)] / K
    out["train_step_ms_b1_one_call_per_step"] = _median_ms(run(1, 1), repeats, inner=20)
    out["train_step_ms_b32"] = _median_ms(run(4, 32), repeats) / 4
    fwd = jax.jit(lambda p, g: models.apply(cfg, p, g))
    out["forward_ms_b1"] = _median_ms(lambda: fwd(params, gs[0]), repeats, inner=50)
    # achieved product rates: XLA's own FLOP count (cost analysis) over the measured times, and the
    # step's largest product ([160, 300] @ [300, 300]) timed alone, as the rate one product gets
    # here
    out["forward_mflop"] = _xla_flops(fwd, params, gs[0]) / 1e6
    loss = jax.jit(jax.grad(lambda p, g: jnp.sum(models.apply(cfg, p, g) ** 2)))
    out["train_step_mflop"] = _xla_flops(loss, params, gs[0]) / 1e6  # forward + backward
    out["forward_gflops_b1"] = out["forward_mflop"] / out["forward_ms_b1"]
    out["train_step_gflops_b1"] = out["train_step_mflop"] / out["train_step_ms_b1"]
    a, w = jnp.ones((N_EDGES, 300)), jnp.ones((300, 300))
    mm = jax.jit(lambda a, w: a @ w)
    out["largest_product_gflops"] = (
        2 * N_EDGES * 300 * 300 / 1e6 / _median_ms(lambda: mm(a, w), repeats, inner=50)
    )
    cfg_naive = models.ModelConfig.thesis("propnet", factorised=False)
    fwd_naive = jax.jit(lambda p, g: models.apply(cfg_naive, p, g))
    out["forward_ms_b1_unfactorised"] = _median_ms(
        lambda: fwd_naive(params, gs[0]), repeats, inner=50
    )

    # rollouts on an analytic 800-frame trajectory (34 object nodes + 3 fingertips)
    from deformjax.dynamics.rollouts import (
        ModelVelocity,
        rollout_loop,
        rollout_many,
        rollout_trajectory,
    )

    gcfg = G.GraphConfig()
    frames = 200 if quick else 800
    tracks = [
        D.demo_tracks(seed=s, frames=frames, num_nodes=N_OBJ, capacity=N_OBJ) for s in range(16)
    ]
    cap = max(G.object_edge_capacity(t.adjacency) for t in tracks)
    trajs = [G.trajectory_from_tracks(t, gcfg, object_edge_capacity_=cap) for t in tracks]
    norm = G.Normalisation(jnp.zeros(23), jnp.ones(23), jnp.zeros(3), jnp.ones(3))  # timing only
    args = (params, norm)
    vel = ModelVelocity(cfg)
    t0 = trajs[0]
    out["rollout_frames"] = frames
    out["rollout_edges"] = int(trajs[0].object_senders.shape[1] + 3 * N_OBJ)
    # edges the model sees per rollout step: object edges + the active contact candidates, up to
    # this many (see rollout.make_step; frames with more active contacts use all 3 M)
    from deformjax.dynamics.rollouts import default_contact_capacity

    out["rollout_contact_capacity"] = default_contact_capacity(N_OBJ)
    out["rollout_model_edges"] = int(
        trajs[0].object_senders.shape[1] + out["rollout_contact_capacity"]
    )
    out["rollout_800_scan_ms"] = _median_ms(
        lambda: rollout_trajectory(vel, args, t0, 10_000), repeats
    )
    out["rollout_800_loop_ms"] = _median_ms(
        lambda: rollout_loop(vel, args, trajs[0], 10_000)[1], max(1, repeats // 2)
    )
    stacked_t = G.stack_trajectories(trajs)
    out["rollout_vmap16_ms"] = _median_ms(
        lambda: rollout_many(vel, args, stacked_t, 10_000), max(1, repeats // 2)
    )
    out["rollout_loop_over_scan"] = out["rollout_800_loop_ms"] / out["rollout_800_scan_ms"]
    out["rollout_vmap16_throughput_gain"] = (
        16 * out["rollout_800_scan_ms"] / out["rollout_vmap16_ms"]
    )

    # the same three with bfloat16 operands in the products (ModelConfig.matmul_dtype, beyond the
    # thesis)
    bf = models.ModelConfig.thesis("propnet", matmul_dtype="bfloat16")
    chunk_bf = T.make_train_chunk(bf, tcfg, layout, 1 / 30)
    b1 = batches(K, 1)
    out["train_step_ms_b1_bf16"] = (
        _median_ms(
            lambda: chunk_bf(
                params,
                opt_state,
                np.float32(1),
                norm,
                b1,
                np.ones(K, bool),
                np.int32(1),
                np.int32(0),
            )[2],
            repeats,
        )
        / K
    )
    fwd_bf = jax.jit(lambda p, g: models.apply(bf, p, g))
    out["forward_ms_b1_bf16"] = _median_ms(lambda: fwd_bf(params, gs[0]), repeats, inner=50)
    vel_bf = ModelVelocity(bf)
    out["rollout_800_scan_ms_bf16"] = _median_ms(
        lambda: rollout_trajectory(vel_bf, args, t0, 10_000), repeats
    )
    out["bf16_train_float32_products"] = _float32_products(
        chunk_bf.lower(
            params, opt_state, np.float32(1), norm, b1, np.ones(K, bool), np.int32(1), np.int32(0)
        )
        .compile()
        .as_text()
    )
    out["bf16_speedup_train_b1"] = out["train_step_ms_b1"] / out["train_step_ms_b1_bf16"]
    out["bf16_speedup_rollout_800"] = out["rollout_800_scan_ms"] / out["rollout_800_scan_ms_bf16"]
    out.update(bench_relational(repeats, trajs, out, K))
    return out


def bench_relational(repeats: int, trajs: list, propnet: dict, K: int) -> dict:
    """The relational model (``ModelConfig.relational()``) as its training runs it (samples with
    random-walk noise built inside the jitted ``lax.scan`` of K steps, batch 1 and 8, from the
    trajectories as :func:`relational.model_view` gives them) and its 800-frame scan rollout,
    with the ratios to PropNet's step and rollout measured above."""
    from deformjax.dynamics import relational, relational_training
    from deformjax.dynamics import training as T
    from deformjax.dynamics.rollouts import ModelVelocity, rollout_trajectory

    cfg = models.ModelConfig.relational()
    out = {"relational_params": None}
    # the trajectories as the model sees them in training and rollout alike (its velocities, its
    # contact radius, its rest frames where it reads the rest shape), and its z-score on the first
    # one (the values do not change the time; the feature layout must be the model's)
    fd = relational.model_view(G.stack_trajectories(trajs), cfg)
    one = jax.tree.map(lambda a: a[0], fd)
    first = jax.tree.map(lambda a: a[:1], fd)
    norm = relational.fit_normalisation(first, cfg.target, cfg.rest_strain)
    norm = G.Normalisation(*[jnp.asarray(x) for x in norm])
    for B in (1, 8):
        tcfg = T.TrainConfig(batch_size=B, velocity_noise_mps=1e-3)
        state = T.init_state(cfg, tcfg)
        out["relational_params"] = models.num_params(state.params)
        chunk = relational_training._make_chunk(cfg, relational_training._step_key(tcfg))
        rng = np.random.default_rng(B)
        ii = rng.integers(0, len(trajs), (K, B)).astype(np.int64)
        tt = rng.integers(0, fd.positions.shape[1] - 1, (K, B)).astype(np.int64)
        seed, epoch, first_step = np.int32(1), np.int32(0), np.int32(0)
        scale = np.ones(K, np.float32)  # each step's update scale (plateau x schedule)
        run = (state, scale, norm, fd, ii, tt, np.ones(K, bool), seed, epoch, first_step)
        out[f"relational_train_step_ms_b{B}"] = (
            _median_ms(lambda c=chunk, a=run: c(*a)[1], repeats) / K
        )
    out["relational_train_step_over_propnet_b1"] = (
        out["relational_train_step_ms_b1"] / propnet["train_step_ms_b1"]
    )
    vel = ModelVelocity(cfg)
    out["relational_rollout_800_scan_ms"] = _median_ms(
        lambda: rollout_trajectory(vel, (state.params, norm), one, 10_000), repeats
    )
    out["relational_rollout_over_propnet_800"] = (
        out["relational_rollout_800_scan_ms"] / propnet["rollout_800_scan_ms"]
    )
    out["relational_model_cfg"] = cfg.to_dict()
    out.update(bench_relational_thesis_preset(repeats, trajs, propnet, K))
    return out


def bench_relational_thesis_preset(repeats: int, trajs: list, propnet: dict, K: int) -> dict:
    """The thesis preset's relational model (the rest shape's strain and displacement as inputs,
    its rollouts calibrated at rest): its training step at batch 1 and at the preset's batch 8,
    single-step and on 3-step unrolls of its own predictions (``multi_step=3``, what its last
    epochs train; at batch 8 also per sample over PropNet's batch-1 step), and its
    800-frame scan rollout calibrated (the rest bias included), with the ratios to PropNet's
    step and rollout measured above (``relational_preset_*``)."""
    from deformjax.dynamics import relational, relational_training
    from deformjax.dynamics import training as T
    from deformjax.dynamics.rollouts import ModelVelocity, rollout_trajectory

    cfg = models.ModelConfig.relational(
        rest_displacement=True, rest_strain=True, rest_calibration=True
    )
    fd = relational.model_view(G.stack_trajectories(trajs), cfg)
    one = jax.tree.map(lambda a: a[0], fd)
    norm = relational.fit_normalisation(jax.tree.map(lambda a: a[:1], fd), cfg.target, True)
    norm = G.Normalisation(*[jnp.asarray(x) for x in norm])
    out = {}
    for B, k in ((1, 1), (1, 3), (8, 1), (8, 3)):
        tcfg = T.TrainConfig(batch_size=B, velocity_noise_mps=1e-3, multi_step=k)
        state = T.init_state(cfg, tcfg)
        chunk = relational_training._make_chunk(cfg, relational_training._step_key(tcfg))
        rng = np.random.default_rng([B, k])
        ii = rng.integers(0, len(trajs), (K, B)).astype(np.int64)
        tt = rng.integers(0, fd.positions.shape[1] - 1 - k, (K, B)).astype(np.int64)
        scale = np.ones(K, np.float32)
        run = (state, scale, norm, fd, ii, tt, np.ones(K, bool), np.int32(1), np.int32(0),
               np.int32(0))  # fmt: skip
        key = f"relational_preset_train_step_ms_b{B}_unroll{k}"
        out[key] = _median_ms(lambda c=chunk, a=run: c(*a)[1], repeats) / K
        if B == 1:
            out[f"{key}_over_propnet"] = out[key] / propnet["train_step_ms_b1"]
        else:  # the preset trains at batch 8, PropNet (Section 4.4) at batch 1: per sample
            out[f"{key}_per_sample_over_propnet"] = out[key] / B / propnet["train_step_ms_b1"]
    out["relational_preset_rollout_800_scan_ms"] = _median_ms(
        lambda: rollout_trajectory(ModelVelocity(cfg), (state.params, norm), one, 10_000),
        repeats,
    )
    out["relational_preset_rollout_over_propnet_800"] = (
        out["relational_preset_rollout_800_scan_ms"] / propnet["rollout_800_scan_ms"]
    )
    return out


def bench_torch(repeats: int, threads: int) -> tuple[float | None, float | None]:
    """(wall ms, process CPU ms) of one batch-1 training step in PyTorch; (None, None) without
    torch."""
    try:
        import torch
    except ImportError:
        return None, None
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    nn = torch.nn

    class Net(nn.Module):  # DPI-Net layout, straightforward (concatenations on the edges)
        def __init__(self):
            super().__init__()
            self.ne = nn.Sequential(nn.Linear(23, 200), nn.ReLU(), nn.Linear(200, 200), nn.ReLU())
            self.re = nn.Sequential(
                nn.Linear(46, 300),
                nn.ReLU(),
                nn.Linear(300, 300),
                nn.ReLU(),
                nn.Linear(300, 200),
                nn.ReLU(),
            )
            self.rp = nn.Linear(600, 200)
            self.np_ = nn.Linear(400, 200)
            self.dec = nn.Sequential(
                nn.Linear(200, 200), nn.ReLU(), nn.Linear(200, 200), nn.ReLU(), nn.Linear(200, 3)
            )

        def forward(self, x, s, r):
            c_o = self.ne(x)
            c_r = self.re(torch.cat([x[r], x[s]], 1))
            h = torch.zeros(x.shape[0], 200)
            for _ in range(2):
                e = torch.relu(self.rp(torch.cat([c_r, h[r], h[s]], 1)))
                agg = torch.zeros_like(h).index_add_(0, r, e)
                h = torch.relu(self.np_(torch.cat([c_o, agg], 1)) + h)
            return self.dec(h)

    net = Net()
    assert sum(p.numel() for p in net.parameters()) == 491_003
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, betas=(0.9, 0.9999))
    n = N_OBJ + 3
    x = torch.rand(n, 23)
    s = torch.randint(0, n, (N_EDGES,))
    r = torch.randint(0, n, (N_EDGES,))
    y = torch.randn(N_OBJ, 3)

    def step():
        opt.zero_grad()
        loss = ((net(x, s, r)[:N_OBJ] - y) ** 2).mean()
        loss.backward()
        opt.step()
        return loss

    for _ in range(20):
        step()
    times, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(20):
            step()
        times.append((time.perf_counter() - t0) / 20 * 1e3)
        cpu.append((time.process_time() - c0) / 20 * 1e3)
    return statistics.median(times), statistics.median(cpu)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="200-frame rollouts (smoke test)")
    a = p.parse_args(argv)
    out = bench_jax(a.repeats, a.quick)
    # the peer reference is torch's best thread setting: with all cores on a shared machine its
    # OpenMP threads spin-wait and a step can take 10-50x longer than with one thread
    per_threads = {n: bench_torch(a.repeats, n) for n in sorted({1, os.cpu_count() or 1})}
    out["torch_by_threads"] = {
        str(n): {"wall_ms": w, "cpu_ms": c} for n, (w, c) in per_threads.items()
    }
    best = min(per_threads.values(), key=lambda wc: wc[0] if wc[0] is not None else float("inf"))
    out["torch_train_step_ms_b1"], out["torch_train_step_cpu_ms_b1"] = best
    out["speedup_vs_torch_b1"] = (
        out["torch_train_step_ms_b1"] / out["train_step_ms_b1"]
        if out["torch_train_step_ms_b1"]
        else None
    )
    out["graph"] = {"nodes": N_OBJ + 3, "edges": N_EDGES}
    out["devices"] = [str(d) for d in jax.devices()]
    out["cpu_count"] = os.cpu_count()
    out["load_average_1min"] = os.getloadavg()[0]
    out["xla_flags"] = os.environ.get("XLA_FLAGS", "")
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
