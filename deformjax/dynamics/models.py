"""Interaction Network and Propagation Network as segment-sum message passing (thesis Section 4.2).

How the file is organised:

* :class:`ModelConfig` -- sizes and the number of propagation steps L;
  ``ModelConfig.thesis("propnet")`` (L=2) and ``ModelConfig.thesis("in")`` (L=1) both have exactly
  491,003 parameters.
* :class:`PropNet` -- the Flax linen module: PropNet (Algorithm 7) in the DPI-Net code layout the
  thesis follows (Li et al., ICLR 2019, ``models.py``: ``ParticleEncoder``, ``RelationEncoder``,
  ``Propagator``, ``ParticlePredictor``). The Interaction Network (Algorithm 6) is not a second
  copy: it is this model with L=1 (the thesis: "in the case of a propagation step equal to 1,
  PropNet is structurally equivalent to IN"); the relation encoder + relation propagator then play
  phi_r and the node encoder + node propagator + decoder phi_o. The module is the one description
  of the model and holds both ways to run it: :meth:`~PropNet.prepare` cuts its
  parameters into the blocks the factorised forward uses (:class:`Prepared`) and
  :meth:`~PropNet.apply_prepared` runs that forward on them (what ``__call__`` does), so a caller
  that applies the same parameters many times (a rollout) prepares once;
  :meth:`~PropNet.literal` is Algorithm 7 with its literal concatenations, the reference.
* :func:`init_params`, :func:`apply`, :func:`prepare`, :func:`num_params` -- the functional API
  on parameter pytrees; :func:`apply` and :func:`prepare` call the module's methods.

Layout (thesis sizes), ReLU after every layer except the decoder's last:

=====================  ======================================  ================================
Algorithm 7 step       module                                  sizes
=====================  ======================================  ================================
I   node encoder       phi_o^enc(o_i)                          23 -> 200 -> 200
II  edge encoder       phi_r^enc([o_v, o_u]) (receiver first)  46 -> 300 -> 300 -> 200
III edge effect        phi_r([c_k, h_v, h_u])                  600 -> 200 (shared over L steps)
IV  aggregation        sum over incoming edges (segment_sum)
V   node effect        phi_o([c_i, e_i]) + h_i (residual)      400 -> 200 (shared over L steps)
VI  decoder            phi_o^dec(h_i)                          200 -> 200 -> 200 -> 3
=====================  ======================================  ================================

Departures from a literal reading, none of which changes the function computed:

* A linear layer on a concatenation is a sum of per-block products. The relation propagator's
  ``[c_k, h_v, h_u] W`` is computed as ``(c W_c + b)_k + (h W_r)[v_k] + (h W_s)[u_k]``: the
  receiver/sender products run on the N nodes instead of the E edges, and the edge-code part is
  computed once and reused by all L steps; likewise the edge encoder's first layer and the node
  propagator's encoder part. With h^0 = 0 the first step needs no node products at all.
  ``ModelConfig(factorised=False)`` runs the literal concatenations (same parameters; a test checks
  both agree) and serves as the reference.
* Speed-only layout choices (same function up to float32 rounding; tests check each): the
  receiver and sender blocks of a concatenation layer are one product with the side-by-side kernel
  ``h @ [W_r | W_s]`` (one matmul of width 2H instead of two); the kernels are cut into these blocks
  once per call by :meth:`PropNet.prepare` (``lax.split``, whose gradient is a concatenation,
  not a sum of padded copies), and a rollout prepares them once for all its steps; masked edges
  are dropped by the segment sum (their receiver is moved out of range) instead of multiplied by 0
  and added; the products' weight gradients are computed as untransposed matmuls (:func:`_mm`).
* The thesis writes "24D" inputs; its 491,003 parameters come out with 23 (see ../shared/DESIGN.md).
* Weights are initialised like PyTorch's ``nn.Linear`` (uniform +-1/sqrt(fan_in) for kernel and
  bias), as the thesis' DGL/PyTorch models were.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from deformjax.dynamics.graph import Graph


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes of the PropNet / IN (defaults: the thesis' PropNet).

    matmul_dtype: ``"float32"`` (default) or ``"bfloat16"``: the operands of the factorised
    forward's matrix products (accumulation, parameters and everything else stay float32; beyond
    the thesis, for speed on hardware with fast bfloat16 products, see :func:`_mm_bf16`).

    ``kind="relational"`` (beyond the thesis, :mod:`deformjax.dynamics.relational`, built with
    :meth:`relational`) reads the same fields its own way: ``node_encoder`` / ``relation_encoder``
    are its node and edge encoders (their last size is the latent size ``effect``),
    ``propagation_steps`` its message-passing steps, ``decoder_hidden`` its decoder; ``target``
    is what it predicts: ``"velocity"`` (v(t+1), as IN / PropNet) or ``"acceleration"``
    (v(t+1) - v(t)). IN and PropNet predict velocities only. ``contact_motion`` is what the
    relational model's contact nodes carry as their newest velocity: ``"past"`` (v(t), as every
    node) or ``"next"`` (their motion into the predicted frame, ``(x(t+1) - x(t)) / dt``: the
    fingertips are observed in every frame of a rollout; :func:`deformjax.dynamics.relational.
    with_finite_differences`). IN and PropNet take ``"past"`` only. ``contact_radius_factor``
    scales the contact radius of the relational model's contact edges (the dataset's radius, the
    thesis' 2.3 cm, times the factor; IN and PropNet: 1): its edges carry the relative
    displacement, so it can tell a touched node from a near one, and the radius only has to reach
    every node a fingertip pushes. ``contact_orientation`` (relational only) puts each
    fingertip's pressing direction and the node's signed distance along it on the relational
    model's contact edges (:func:`deformjax.dynamics.relational.edge_inputs`); it needs
    trajectories with fingertip orientations (3-D poses; 2-D pushers have none).
    ``rest_geometry`` (relational only) puts on every edge its rest-space displacement
    ``x_u^0 - x_v^0`` and length beside the world-space ones, the rest shape x^0 being each
    node's position at the first frame of its presence, a fingertip's its current position
    (MeshGraphNets' mesh-space edge features); ``rest_displacement`` gives every object node
    its displacement from rest ``x_v - x_v^0`` (:mod:`deformjax.dynamics.relational`);
    ``rest_strain`` puts on every edge instead the strain, world minus rest displacement
    ``(x_u - x_u^0) - (x_v - x_v^0)``, and its length, with the displacements from rest
    z-scored on their own (the node feature of ``rest_displacement`` too); it excludes
    ``rest_geometry``. All default off (docs/dynamics_scoring.md: none clearly helps); a
    configuration saved before they existed reads as off. ``rest_calibration`` (relational only,
    a rule of its rollouts, the validation rollouts that choose its kept epoch among them, not of
    its training steps) subtracts from every velocity the model predicts
    in a rollout the velocity it predicts for the object at rest, frame 0's object untouched and
    without motion in its history (:class:`deformjax.dynamics.rollouts.RestCalibrated`), so a
    still object stays still; off by default, a configuration saved before it existed reads as
    off.
    """

    kind: str = "propnet"
    node_features: int = 23
    out_features: int = 3
    node_encoder: tuple[int, ...] = (200, 200)
    relation_encoder: tuple[int, ...] = (300, 300, 200)
    effect: int = 200
    decoder_hidden: tuple[int, ...] = (200, 200)
    propagation_steps: int = 2
    factorised: bool = True
    matmul_dtype: str = "float32"
    target: str = "velocity"
    contact_motion: str = "past"
    contact_radius_factor: float = 1.0
    contact_orientation: bool = False
    rest_geometry: bool = False
    rest_displacement: bool = False
    rest_strain: bool = False
    rest_calibration: bool = False

    def __post_init__(self):
        object.__setattr__(self, "node_encoder", tuple(int(x) for x in self.node_encoder))
        object.__setattr__(self, "relation_encoder", tuple(int(x) for x in self.relation_encoder))
        object.__setattr__(self, "decoder_hidden", tuple(int(x) for x in self.decoder_hidden))
        if self.kind not in KINDS:
            raise ValueError(f"ModelConfig.kind must be one of {KINDS}, got {self.kind!r}")
        if self.target not in TARGETS or (self.kind != "relational" and self.target != "velocity"):
            raise ValueError(
                f"ModelConfig.target must be one of {TARGETS} (IN / PropNet: 'velocity'), got "
                f"{self.target!r} for kind {self.kind!r}"
            )
        if self.contact_motion not in CONTACT_MOTIONS or (
            self.kind != "relational" and self.contact_motion != "past"
        ):
            raise ValueError(
                f"ModelConfig.contact_motion must be one of {CONTACT_MOTIONS} (IN / PropNet: "
                f"'past'), got {self.contact_motion!r} for kind {self.kind!r}"
            )
        object.__setattr__(self, "contact_radius_factor", float(self.contact_radius_factor))
        if not (self.contact_radius_factor > 0 and math.isfinite(self.contact_radius_factor)) or (
            self.kind != "relational" and self.contact_radius_factor != 1.0
        ):
            raise ValueError(
                "ModelConfig.contact_radius_factor must be a positive number (IN / PropNet: 1), "
                f"got {self.contact_radius_factor!r} for kind {self.kind!r}"
            )
        if not isinstance(self.contact_orientation, bool) or (
            self.kind != "relational" and self.contact_orientation
        ):
            raise ValueError(
                "ModelConfig.contact_orientation must be True or False (IN / PropNet: False), "
                f"got {self.contact_orientation!r} for kind {self.kind!r}"
            )
        if self.rest_geometry and self.rest_strain:
            raise ValueError(
                "ModelConfig.rest_geometry (rest displacements in the positions' units) and "
                "rest_strain (displacements from rest z-scored on their own) exclude each other; "
                "choose one"
            )
        for name in ("rest_geometry", "rest_displacement", "rest_strain", "rest_calibration"):
            value = getattr(self, name)
            if not isinstance(value, bool) or (self.kind != "relational" and value):
                raise ValueError(
                    f"ModelConfig.{name} must be True or False (IN / PropNet: False), got "
                    f"{value!r} for kind {self.kind!r}"
                )
        if self.kind == "relational" and not (
            self.node_encoder[-1] == self.relation_encoder[-1] == self.effect
        ):
            raise ValueError(
                "the relational model's node and edge encoders must end in its latent size "
                f"effect={self.effect} (got {self.node_encoder}, {self.relation_encoder})"
            )
        if self.propagation_steps < 1:
            raise ValueError(f"propagation_steps must be >= 1, got {self.propagation_steps}")
        if not self.node_encoder or not self.relation_encoder:
            raise ValueError("node_encoder and relation_encoder need at least one layer")
        if self.matmul_dtype not in _MATMULS:
            raise ValueError(
                f"matmul_dtype must be one of {sorted(_MATMULS)}, got {self.matmul_dtype!r}"
            )
        if self.matmul_dtype != "float32" and not self.factorised:
            raise ValueError(
                "matmul_dtype='bfloat16' needs factorised=True (the literal layout is the float32 "
                "reference)"
            )

    @classmethod
    def thesis(cls, kind: str = "propnet", **overrides) -> ModelConfig:
        """Section 4.4: L=2 for PropNet, L=1 for IN, sizes shared; 491,003 parameters each."""
        if kind not in ("propnet", "in"):
            raise ValueError(f"ModelConfig.thesis: kind must be 'propnet' or 'in', got {kind!r}")
        base = dict(kind=kind, propagation_steps=2 if kind == "propnet" else 1)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def relational(cls, **overrides) -> ModelConfig:
        """The relational learned simulator (beyond the thesis): latent 64, MLPs of one hidden
        layer, 5 message-passing steps, velocity targets, the fingertips' motion into the
        predicted frame on their contact edges, which reach twice the dataset's contact radius
        (docs/dynamics_scoring.md has what was measured against the alternatives)."""
        base = dict(
            kind="relational",
            node_encoder=(64, 64),
            relation_encoder=(64, 64),
            effect=64,
            decoder_hidden=(64,),
            propagation_steps=5,
            contact_motion="next",
            contact_radius_factor=2.0,
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def small(cls, kind: str = "propnet", **overrides) -> ModelConfig:
        """A few-thousand-parameter model of the same layout (tests, quick demos)."""
        base = dict(
            kind=kind,
            propagation_steps={"propnet": 2, "in": 1}.get(kind, 3),
            node_encoder=(32, 32),
            relation_encoder=(32, 32, 32),
            effect=32,
            decoder_hidden=(32, 32),
        )
        base.update(overrides)
        return cls(**base)

    @property
    def uses_rest_shape(self) -> bool:
        """Whether the model reads the nodes' rest shape (``rest_geometry`` or
        ``rest_displacement`` or ``rest_strain``)."""
        return self.rest_geometry or self.rest_displacement or self.rest_strain

    def fitted_to(self, layout) -> ModelConfig:
        """This configuration with the input and output sizes of graphs of ``layout``
        (:class:`~deformjax.dynamics.layout.GraphLayout`): 2D + HD + 2 node features and
        D-dimensional velocities (the thesis' 23 and 3 for D = 3, H = 5)."""
        return dataclasses.replace(self, node_features=layout.num_features, out_features=layout.dim)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        return cls(**d)


KINDS = ("propnet", "in", "relational")
TARGETS = ("velocity", "acceleration")
CONTACT_MOTIONS = ("past", "next")


def _torch_uniform(fan_in: int):
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Linear(nn.Module):
    """``x @ kernel + bias`` with PyTorch's default initialisation; the kernel is exposed so a
    caller can apply row blocks of it separately (:meth:`block`)."""

    in_features: int
    features: int

    def setup(self):
        init = _torch_uniform(self.in_features)
        self.kernel = self.param("kernel", init, (self.in_features, self.features))
        self.bias = self.param("bias", init, (self.features,))

    def __call__(self, x):
        return x @ self.kernel + self.bias

    def block(self, x, start: int, stop: int, bias: bool = False):
        """``x @ kernel[start:stop]`` (+ bias): the contribution of one block of a concatenated
        input."""
        y = x @ self.kernel[start:stop]
        return y + self.bias if bias else y

    def weights(self) -> dict:
        return {"kernel": self.kernel, "bias": self.bias}


def _mlp_layers(sizes: tuple[int, ...], in_features: int, prefix: str):
    layers, d = [], in_features
    for i, s in enumerate(sizes):
        layers.append(Linear(d, s, name=f"{prefix}_{i}"))
        d = s
    return layers


class Prepared(NamedTuple):
    """The parameters cut into the blocks of the factorised forward (:meth:`PropNet.prepare`).

    node_encoder, relation_encoder_rest, decoder: ((kernel, bias), ...) of plain layers.
    relation_encoder_rs: [F, 2 C0], the receiver and sender blocks of the edge encoder's first
    layer side by side (its bias: relation_encoder_bias). relation_code: [C, H], the edge-code block
    of phi_r (bias: relation_bias); relation_rs: [H, 2H], its receiver | sender blocks.
    node_code: [C_o, H] and node_effect: [H, H], the two blocks of phi_o (bias: node_bias).
    """

    node_encoder: tuple
    relation_encoder_rs: jax.Array
    relation_encoder_bias: jax.Array
    relation_encoder_rest: tuple
    relation_code: jax.Array
    relation_rs: jax.Array
    relation_bias: jax.Array
    node_code: jax.Array
    node_effect: jax.Array
    node_bias: jax.Array
    decoder: tuple


@jax.custom_vjp
def _mm(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``x @ kernel`` (x [rows, in]) with a backward pass that XLA:CPU runs faster.

    Autodiff's weight gradient ``x^T @ dy`` contracts the row axis of both operands; XLA:CPU
    runs that form as a generic (Eigen) dot, much slower at these sizes than its library matmul
    (a batch-1 training step's profile shows it; ``experiments/bench_dynamics.py`` times the
    step). The backward here
    materialises ``x^T`` (behind an optimisation barrier, so XLA does not fold the transpose back
    into the dot) and multiplies untransposed. Same values up to float32 summation order.
    """
    return x @ kernel


def _mm_fwd(x, kernel):
    return x @ kernel, (x, kernel)


def _mm_bwd(res, dy):
    x, kernel = res
    xt = jax.lax.optimization_barrier(jnp.swapaxes(x, -1, -2))
    return dy @ jnp.swapaxes(kernel, -1, -2), xt @ dy


_mm.defvjp(_mm_fwd, _mm_bwd)


@jax.custom_vjp
def _mm_bf16(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``x @ kernel`` with bfloat16 operands and float32 accumulation (``matmul_dtype="bfloat16"``).

    Beyond the thesis, for speed: CPUs with AMX-BF16 or AVX512-BF16 (and GPUs) multiply bfloat16
    faster than float32 (on XLA:CPU the products gain most and a training step least, as
    transposes and the Adam update do not get faster; ``experiments/bench_dynamics.py`` times
    both). Parameters, optimizer state, biases,
    sums and the output stay float32; only the operands of the products are rounded to 8 bits of
    mantissa, forward and backward. x: [rows, in] (2-D).

    The backward's two products need transposed operands (``x^T @ dy``, ``dy @ kernel^T``).
    XLA:CPU (jax 0.10) folds such a transpose into the product, and a bfloat16 product in that
    form is then run in float32 (its compiled HLO converts the operands back; YNNPACK, which runs
    the plain ``[M, K] @ [K, N]`` form in bfloat16, does not take it): the backward was no faster
    than float32's. ``experiments/bench_dynamics.py`` counts such products
    (``bf16_train_float32_products``, 0 with this backward). Zero-padding the
    transposed operand along the contraction axis (1-16 zero rows/columns, to a multiple of 16)
    makes it a physical copy that XLA does not fold, and the product stays bfloat16; the padded
    terms are exact zeros, so the values are those of the unpadded product.
    """
    return jnp.dot(
        x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16), preferred_element_type=jnp.float32
    )


def _mm_bf16_fwd(x, kernel):
    xb, kb = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
    return jnp.dot(xb, kb, preferred_element_type=jnp.float32), (xb, kb)


def _padded_transpose(a: jax.Array, axis: int) -> tuple[jax.Array, int]:
    """``a^T`` with 1-16 zero slices appended along ``axis`` of the result (the contraction axis
    of the product it feeds), and the pad width."""
    pad = 16 - a.shape[1 - axis] % 16
    widths = [(0, 0), (0, 0)]
    widths[axis] = (0, pad)
    return jnp.pad(a.T, widths), pad


def _mm_bf16_bwd(res, dy):
    xb, kb = res
    dyb = dy.astype(jnp.bfloat16)
    xt, p = _padded_transpose(xb, axis=1)  # [in, rows + p]
    kt, q = _padded_transpose(kb, axis=0)  # [out + q, in]
    dx = jnp.dot(jnp.pad(dyb, ((0, 0), (0, q))), kt, preferred_element_type=jnp.float32)
    dk = jnp.dot(xt, jnp.pad(dyb, ((0, p), (0, 0))), preferred_element_type=jnp.float32)
    return dx, dk


_mm_bf16.defvjp(_mm_bf16_fwd, _mm_bf16_bwd)
_MATMULS = {"float32": _mm, "bfloat16": _mm_bf16}


class PropNet(nn.Module):
    """PropNet (Algorithm 7) on a :class:`Graph`; with ``propagation_steps=1`` the IN (Algorithm 6).

    Input: a graph with normalised node features [N, F]; output: normalised velocities [N, D]
    (padded nodes return 0). The one description of the model, with two ways to run it:

    * :meth:`prepare` then :meth:`apply_prepared` -- the factorised forward (``cfg.factorised``,
      the default, what ``__call__`` runs). A caller that applies the same parameters many times
      (a rollout) calls ``prepare`` once, through ``module.apply(variables, method="prepare")``,
      and passes its :class:`Prepared` blocks to every ``apply_prepared`` call.
    * :meth:`literal` -- the literal concatenations of Algorithm 7 (``factorised=False``): the
      reference the factorised forward is tested against.
    """

    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        F, H = c.node_features, c.effect
        self.node_encoder = _mlp_layers(c.node_encoder, F, "node_encoder")
        self.relation_encoder = _mlp_layers(c.relation_encoder, 2 * F, "relation_encoder")
        self.relation_propagator = Linear(
            c.relation_encoder[-1] + 2 * H, H, name="relation_propagator"
        )
        self.node_propagator = Linear(c.node_encoder[-1] + H, H, name="node_propagator")
        self.decoder = _mlp_layers(c.decoder_hidden + (c.out_features,), H, "decoder")

    def __call__(self, graph: Graph) -> jax.Array:
        if self.cfg.factorised:
            return self.apply_prepared(self.prepare(), graph)
        return self.literal(graph)

    def prepare(self) -> Prepared:
        """The module's parameters cut into the blocks of the factorised forward (see the module
        docstring): pure array slicing (``lax.split``: its gradient is a concatenation)."""
        c = self.cfg
        F, H, C = c.node_features, c.effect, c.relation_encoder[-1]
        r0 = self.relation_encoder[0]
        r0_r, r0_s = jax.lax.split(r0.kernel, (F, F), axis=0)
        rp = self.relation_propagator
        rp_c, rp_r, rp_s = jax.lax.split(rp.kernel, (C, H, H), axis=0)
        npk = self.node_propagator
        np_c, np_e = jax.lax.split(npk.kernel, (c.node_encoder[-1], H), axis=0)
        plain = lambda layers: tuple((m.kernel, m.bias) for m in layers)
        return Prepared(
            node_encoder=plain(self.node_encoder),
            relation_encoder_rs=jnp.concatenate([r0_r, r0_s], axis=1),
            relation_encoder_bias=r0.bias,
            relation_encoder_rest=plain(self.relation_encoder[1:]),
            relation_code=rp_c,
            relation_rs=jnp.concatenate([rp_r, rp_s], axis=1),
            relation_bias=rp.bias,
            node_code=np_c,
            node_effect=np_e,
            node_bias=npk.bias,
            decoder=plain(self.decoder),
        )

    def apply_prepared(self, w: Prepared, graph: Graph) -> jax.Array:
        """The factorised PropNet (Algorithm 7, steps I-VI) on :meth:`prepare`-d blocks ``w``.

        Reads no parameter of the module itself (``w`` holds them all), so it runs with empty
        variables: ``PropNet(cfg).apply({}, w, graph, method="apply_prepared")``."""
        c = self.cfg
        mm = _MATMULS[c.matmul_dtype]  # float32 or bfloat16 operands
        x, s, r = graph.nodes, graph.senders, graph.receivers
        N, H = x.shape[0], c.effect
        C0 = c.relation_encoder[0]
        # masked edges get a receiver out of range: the segment sum (mode FILL_OR_DROP) drops them,
        # exactly what multiplying their effect by 0 and adding it would do
        r_sum = jnp.where(graph.edge_mask, r, N)

        # I. node encoder c^o_i
        code_o = x
        for k, b in w.node_encoder:
            code_o = nn.relu(mm(code_o, k) + b)

        # II. edge encoder c^r_k on [o_receiver, o_sender]: first layer as node products
        xw = mm(x, w.relation_encoder_rs)  # [N, 2 C0]: receiver | sender
        z = nn.relu((xw[:, :C0] + w.relation_encoder_bias)[r] + xw[:, C0:][s])
        for k, b in w.relation_encoder_rest:
            z = nn.relu(mm(z, k) + b)

        edge_const = mm(z, w.relation_code) + w.relation_bias  # constant across the L steps
        node_const = mm(code_o, w.node_code) + w.node_bias
        h = jnp.zeros((N, H), x.dtype)  # h^0 = 0
        for step in range(c.propagation_steps):
            # III. edge effect e^l_k = phi_r(c^r_k, h_receiver, h_sender); h^0 = 0 adds nothing
            pre = edge_const
            if step > 0:
                hw = mm(h, w.relation_rs)  # [N, 2H]: receiver | sender
                pre = pre + hw[:, :H][r] + hw[:, H:][s]
            # IV. sum of incoming (unmasked) edge effects per node
            agg = jax.ops.segment_sum(nn.relu(pre), r_sum, num_segments=N)
            # V. node effect with DPI-Net's residual: relu(W [c_i, e_i] + b + h^{l-1})
            h = nn.relu(node_const + mm(agg, w.node_effect) + h)

        # VI. decoder
        y = h
        for k, b in w.decoder[:-1]:
            y = nn.relu(mm(y, k) + b)
        k, b = w.decoder[-1]
        y = mm(y, k) + b
        return y * graph.node_mask[:, None].astype(y.dtype)

    def literal(self, graph: Graph) -> jax.Array:
        """Algorithm 7 with its literal concatenations, on the module's own parameters (the
        float32 reference of the factorised forward; same parameters)."""
        c = self.cfg
        x, s, r = graph.nodes, graph.senders, graph.receivers
        N, H = x.shape[0], c.effect
        edge_mask = graph.edge_mask[:, None].astype(x.dtype)

        # I. node encoder c^o_i
        code_o = x
        for layer in self.node_encoder:
            code_o = nn.relu(layer(code_o))
        # II. edge encoder c^r_k on [o_receiver, o_sender]
        z = nn.relu(self.relation_encoder[0](jnp.concatenate([x[r], x[s]], axis=-1)))
        for layer in self.relation_encoder[1:]:
            z = nn.relu(layer(z))
        code_r = z

        rel, node = self.relation_propagator, self.node_propagator
        h = jnp.zeros((N, H), x.dtype)  # h^0 = 0
        for _ in range(c.propagation_steps):
            # III. edge effect e^l_k = phi_r(c^r_k, h_receiver, h_sender)
            effect = nn.relu(rel(jnp.concatenate([code_r, h[r], h[s]], axis=-1))) * edge_mask
            # IV. sum of incoming edge effects per node
            agg = jax.ops.segment_sum(effect, r, num_segments=N)
            # V. node effect with DPI-Net's residual: relu(W [c_i, e_i] + b + h^{l-1})
            h = nn.relu(node(jnp.concatenate([code_o, agg], axis=-1)) + h)

        # VI. decoder
        y = h
        for layer in self.decoder[:-1]:
            y = nn.relu(layer(y))
        y = self.decoder[-1](y)
        return y * graph.node_mask[:, None].astype(y.dtype)


def _dummy_graph(cfg: ModelConfig) -> Graph:
    return Graph(
        jnp.zeros((2, cfg.node_features), jnp.float32),
        jnp.zeros((1,), jnp.int32),
        jnp.ones((1,), jnp.int32),
        jnp.ones((2,), bool),
        jnp.ones((1,), bool),
        jnp.zeros((2, cfg.out_features), jnp.float32) if cfg.contact_orientation else None,
        jnp.zeros((2, cfg.out_features), jnp.float32) if cfg.uses_rest_shape else None,
    )


def _module(model_cfg: ModelConfig) -> nn.Module:
    """The Flax module of ``model_cfg``: :class:`PropNet` (IN, PropNet) or the relational model."""
    if model_cfg.kind == "relational":
        from deformjax.dynamics.relational import RelationalSimulator  # it imports this module

        return RelationalSimulator(model_cfg)
    return PropNet(model_cfg)


def init_params(model_cfg: ModelConfig, key: jax.Array):
    """The parameter pytree of ``model_cfg``: PyTorch's ``nn.Linear`` initialisation (kernel and
    bias uniform in +-1/sqrt(fan_in)), drawn from ``key``. Same key, same parameters.

    The structure comes from Flax (``jax.eval_shape`` of ``PropNet.init``: traced, not compiled);
    the values are drawn with NumPy's generator seeded by the key's data, because a jitted Flax init
    spends seconds compiling random-number kernels on CPU and an eager one compiles every op.
    """
    module = _module(model_cfg)
    shapes = jax.eval_shape(lambda k: module.init(k, _dummy_graph(model_cfg)), key)["params"]
    seed = np.asarray(jax.random.key_data(key)).astype(np.uint32).ravel().tolist()
    rng = np.random.default_rng(seed)
    out = {}
    for name in sorted(shapes):
        fan_in = shapes[name]["kernel"].shape[0]
        bound = 1.0 / math.sqrt(fan_in)
        out[name] = {
            k: jnp.asarray(rng.uniform(-bound, bound, shapes[name][k].shape).astype(np.float32))
            for k in ("kernel", "bias")
        }
    return out


def prepare(model_cfg: ModelConfig, params) -> Prepared:
    """``params`` cut into the blocks of the factorised forward (:meth:`PropNet.prepare`).

    :func:`apply` accepts the result in place of ``params``, so a rollout prepares once instead of
    once per step."""
    return PropNet(model_cfg).apply({"params": params}, method="prepare")


def apply(model_cfg: ModelConfig, params, graph: Graph) -> jax.Array:
    """Normalised velocities [N, out_features] predicted for a graph with normalised features.

    ``params``: the parameter pytree or its :func:`prepare`-d blocks (factorised models only); both
    run the module's own methods (:meth:`PropNet.apply_prepared`, :meth:`PropNet.literal`). The
    relational model returns its normalised target (velocity or velocity change)."""
    if model_cfg.kind == "relational":
        return _module(model_cfg).apply({"params": params}, graph)
    if isinstance(params, Prepared):
        if not model_cfg.factorised:
            raise ValueError(
                "prepared parameters are for factorised models (ModelConfig.factorised=True)"
            )
        return PropNet(model_cfg).apply({}, params, graph, method="apply_prepared")
    return PropNet(model_cfg).apply({"params": params}, graph)


def num_params(params) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
