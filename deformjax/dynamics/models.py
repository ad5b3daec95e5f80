"""Interaction Network and Propagation Network as segment-sum message passing (thesis Section 4.2).

How the file is organised:

* :class:`ModelConfig` -- sizes and the number of propagation steps L; ``ModelConfig.thesis("propnet")``
  (L=2) and ``ModelConfig.thesis("in")`` (L=1) both have exactly 491,003 parameters.
* :class:`PropNet` -- the Flax linen module: PropNet (Algorithm 7) in the DPI-Net code layout the
  thesis follows (Li et al., ICLR 2019, ``models.py``: ``ParticleEncoder``, ``RelationEncoder``,
  ``Propagator``, ``ParticlePredictor``). The Interaction Network (Algorithm 6) is not a second copy:
  it is this model with L=1 (the thesis: "in the case of a propagation step equal to 1, PropNet is
  structurally equivalent to IN"); the relation encoder + relation propagator then play phi_r and the
  node encoder + node propagator + decoder phi_o.
* :func:`init_params`, :func:`apply`, :func:`num_params` -- the functional API.

Layout (thesis sizes), ReLU after every layer except the decoder's last:

=====================  ======================================  ========================================
Algorithm 7 step        module                                  sizes
=====================  ======================================  ========================================
I   node encoder        phi_o^enc(o_i)                          23 -> 200 -> 200
II  edge encoder        phi_r^enc([o_v, o_u]) (receiver first)  46 -> 300 -> 300 -> 200
III edge effect         phi_r([c_k, h_v, h_u])                  600 -> 200 (shared over the L steps)
IV  aggregation         sum over incoming edges (segment_sum)
V   node effect         phi_o([c_i, e_i]) + h_i (residual)      400 -> 200 (shared over the L steps)
VI  decoder             phi_o^dec(h_i)                          200 -> 200 -> 200 -> 3
=====================  ======================================  ========================================

Departures from a literal reading, none of which changes the function computed:

* A linear layer on a concatenation is a sum of per-block products. The relation propagator's
  ``[c_k, h_v, h_u] W`` is computed as ``(c W_c + b)_k + (h W_r)[v_k] + (h W_s)[u_k]``: the
  receiver/sender products run on the N nodes instead of the E edges, and the edge-code part is
  computed once and reused by all L steps; likewise the edge encoder's first layer and the node
  propagator's encoder part. With h^0 = 0 the first step needs no node products at all.
  ``ModelConfig(factorised=False)`` runs the literal concatenations (same parameters; a test checks
  both agree) and serves as the reference.
* The thesis writes "24D" inputs; its 491,003 parameters come out with 23 (see ../shared/DESIGN.md).
* Weights are initialised like PyTorch's ``nn.Linear`` (uniform +-1/sqrt(fan_in) for kernel and bias),
  as the thesis' DGL/PyTorch models were.
"""

from __future__ import annotations

import dataclasses
import math
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics.graph import Graph

@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes of the PropNet / IN (defaults: the thesis' PropNet)."""

    kind: str = "propnet"
    node_features: int = 23
    out_features: int = 3
    node_encoder: tuple[int, ...] = (200, 200)
    relation_encoder: tuple[int, ...] = (300, 300, 200)
    effect: int = 200
    decoder_hidden: tuple[int, ...] = (200, 200)
    propagation_steps: int = 2
    factorised: bool = True

    def __post_init__(self):
        object.__setattr__(self, "node_encoder", tuple(int(x) for x in self.node_encoder))
        object.__setattr__(self, "relation_encoder", tuple(int(x) for x in self.relation_encoder))
        object.__setattr__(self, "decoder_hidden", tuple(int(x) for x in self.decoder_hidden))
        if self.kind not in ("propnet", "in"):
            raise ValueError(f"ModelConfig.kind must be 'propnet' or 'in', got {self.kind!r}")
        if self.propagation_steps < 1:
            raise ValueError(f"propagation_steps must be >= 1, got {self.propagation_steps}")
        if not self.node_encoder or not self.relation_encoder:
            raise ValueError("node_encoder and relation_encoder need at least one layer")

    @classmethod
    def thesis(cls, kind: str = "propnet", **overrides) -> "ModelConfig":
        """Section 4.4: L=2 for PropNet, L=1 for IN, sizes shared; 491,003 parameters each."""
        if kind not in ("propnet", "in"):
            raise ValueError(f"ModelConfig.thesis: kind must be 'propnet' or 'in', got {kind!r}")
        base = dict(kind=kind, propagation_steps=2 if kind == "propnet" else 1)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def small(cls, kind: str = "propnet", **overrides) -> "ModelConfig":
        """A few-thousand-parameter model of the same layout (tests, quick demos)."""
        base = dict(kind=kind, propagation_steps=2 if kind == "propnet" else 1, node_encoder=(32, 32),
                    relation_encoder=(32, 32, 32), effect=32, decoder_hidden=(32, 32))
        base.update(overrides)
        return cls(**base)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        return cls(**d)


def _torch_uniform(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)
    return init


class Linear(nn.Module):
    """``x @ kernel + bias`` with PyTorch's default initialisation; the kernel is exposed so a caller
    can apply row blocks of it separately (:meth:`block`)."""

    in_features: int
    features: int

    def setup(self):
        init = _torch_uniform(self.in_features)
        self.kernel = self.param("kernel", init, (self.in_features, self.features))
        self.bias = self.param("bias", init, (self.features,))

    def __call__(self, x):
        return x @ self.kernel + self.bias

    def block(self, x, start: int, stop: int, bias: bool = False):
        """``x @ kernel[start:stop]`` (+ bias): the contribution of one block of a concatenated input."""
        y = x @ self.kernel[start:stop]
        return y + self.bias if bias else y


def _mlp_layers(sizes: tuple[int, ...], in_features: int, prefix: str):
    layers, d = [], in_features
    for i, s in enumerate(sizes):
        layers.append(Linear(d, s, name=f"{prefix}_{i}"))
        d = s
    return layers


class PropNet(nn.Module):
    """PropNet (Algorithm 7) on a :class:`Graph`; with ``propagation_steps=1`` the IN (Algorithm 6).

    Input: a graph with normalised node features [N, F]; output: normalised velocities [N, 3]
    (padded nodes return 0).
    """

    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        F, H = c.node_features, c.effect
        self.node_encoder = _mlp_layers(c.node_encoder, F, "node_encoder")
        self.relation_encoder = _mlp_layers(c.relation_encoder, 2 * F, "relation_encoder")
        self.relation_propagator = Linear(c.relation_encoder[-1] + 2 * H, H, name="relation_propagator")
        self.node_propagator = Linear(c.node_encoder[-1] + H, H, name="node_propagator")
        self.decoder = _mlp_layers(c.decoder_hidden + (c.out_features,), H, "decoder")

    def __call__(self, graph: Graph) -> jax.Array:
        c = self.cfg
        x, s, r = graph.nodes, graph.senders, graph.receivers
        N, F, H = x.shape[0], c.node_features, c.effect
        C = c.relation_encoder[-1]
        edge_mask = graph.edge_mask[:, None].astype(x.dtype)

        # I. node encoder c^o_i
        code_o = x
        for layer in self.node_encoder:
            code_o = nn.relu(layer(code_o))

        # II. edge encoder c^r_k on [o_receiver, o_sender]
        first = self.relation_encoder[0]
        if c.factorised:
            z = (first.block(x, 0, F) + first.bias)[r] + first.block(x, F, 2 * F)[s]
        else:
            z = first(jnp.concatenate([x[r], x[s]], axis=-1))
        z = nn.relu(z)
        for layer in self.relation_encoder[1:]:
            z = nn.relu(layer(z))
        code_r = z

        rel, node = self.relation_propagator, self.node_propagator
        if c.factorised:
            edge_const = rel.block(code_r, 0, C, bias=True)         # constant across the L steps
            node_const = node.block(code_o, 0, code_o.shape[-1], bias=True)
        h = jnp.zeros((N, H), x.dtype)                                # h^0 = 0
        for step in range(c.propagation_steps):
            # III. edge effect e^l_k = phi_r(c^r_k, h_receiver, h_sender)
            if c.factorised:
                pre = edge_const
                if step > 0:  # h^0 = 0 contributes nothing
                    pre = pre + rel.block(h, C, C + H)[r] + rel.block(h, C + H, C + 2 * H)[s]
            else:
                pre = rel(jnp.concatenate([code_r, h[r], h[s]], axis=-1))
            effect = nn.relu(pre) * edge_mask
            # IV. sum of incoming edge effects per node
            agg = jax.ops.segment_sum(effect, r, num_segments=N)
            # V. node effect with DPI-Net's residual: relu(W [c_i, e_i] + b + h^{l-1})
            if c.factorised:
                h = nn.relu(node_const + node.block(agg, code_o.shape[-1], code_o.shape[-1] + H) + h)
            else:
                h = nn.relu(node(jnp.concatenate([code_o, agg], axis=-1)) + h)

        # VI. decoder
        y = h
        for layer in self.decoder[:-1]:
            y = nn.relu(layer(y))
        y = self.decoder[-1](y)
        return y * graph.node_mask[:, None].astype(y.dtype)


def _dummy_graph(cfg: ModelConfig) -> Graph:
    return Graph(jnp.zeros((2, cfg.node_features), jnp.float32), jnp.zeros((1,), jnp.int32),
                 jnp.ones((1,), jnp.int32), jnp.ones((2,), bool), jnp.ones((1,), bool))


def init_params(model_cfg: ModelConfig, key: jax.Array):
    """The parameter pytree of ``model_cfg``: PyTorch's ``nn.Linear`` initialisation (kernel and bias
    uniform in +-1/sqrt(fan_in)), drawn from ``key``. Same key, same parameters.

    The structure comes from Flax (``jax.eval_shape`` of ``PropNet.init``: traced, not compiled); the
    values are drawn with NumPy's generator seeded by the key's data, because a jitted Flax init
    spends seconds compiling random-number kernels on CPU and an eager one compiles every op.
    """
    shapes = jax.eval_shape(lambda k: PropNet(model_cfg).init(k, _dummy_graph(model_cfg)), key)["params"]
    seed = np.asarray(jax.random.key_data(key)).astype(np.uint32).ravel().tolist()
    rng = np.random.default_rng(seed)
    out = {}
    for name in sorted(shapes):
        fan_in = shapes[name]["kernel"].shape[0]
        bound = 1.0 / math.sqrt(fan_in)
        out[name] = {k: jnp.asarray(rng.uniform(-bound, bound, shapes[name][k].shape).astype(np.float32))
                     for k in ("kernel", "bias")}
    return out


def apply(model_cfg: ModelConfig, params, graph: Graph) -> jax.Array:
    """Normalised velocities [N, out_features] predicted for a graph with normalised features."""
    return PropNet(model_cfg).apply({"params": params}, graph)


def num_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
