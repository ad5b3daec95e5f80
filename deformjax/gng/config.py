"""All settings of GNG, C-GNG and BC-GNG in one frozen, hashable dataclass.

``Config`` is a static argument of every jitted function in :mod:`deformjax.gng` (it is hashed
by ``jax.jit``), so it holds only numbers, strings and tuples. ``Config.thesis(method)`` returns
the settings of thesis Section 3.3 (see ``../shared/DESIGN.md``); any field can be overridden.

The method's own settings (``eps_b``, ``eps_n``, ``max_age``, ``sigma``, ``max_iters``) follow
``method`` and ``object_name`` wherever a Config is made: left out (``None``), each takes the
thesis value of that method and object (the towel's outlier sigma is 0.6 x QE_max, every other
object's 4 x QE_max), so ``Config(method="cgng")`` is C-GNG as the thesis runs it, and
``cfg.replace(method="gng")`` moves every such field that was left out to the new method's
value; a value that was given is kept, even one equal to a thesis value. Which fields were left
out is remembered outside the dataclass fields (not compared, hashed or shown), and
``object_name`` is not compared or hashed either: both only decide values when a Config is made
or replaced, so configs with the same settings are equal and share one compilation.

The optax transformation that applies BC-GNG's Eq. 3.7 displacement is *named* here
(``optimizer`` + ``schedule`` with their keyword tuples) and built by
:meth:`Config.optimizer_transform` at trace time, which keeps the config hashable.

Field groups:

* what runs: ``method``, ``object_name`` (for the per-object settings), ``capacity`` (M, fixed
  node slots), ``growth``;
* stopping: ``qe_max`` (m, Eq. 3.1 target), ``min_iters``, ``max_iters`` (ADAPTATION iterations of
  a frame), ``converge_tol`` (the update's convergence), ``grow_max_iters`` (iterations of the
  first-frame growth);
* the method's own ADAPTATION (Alg. 2 / Eq. 3.2-3.7): ``eps_b``, ``eps_n``, ``max_age``, ``sigma``;
* the GNG growth of frame 1 (Alg. 1-3), which C-GNG and BC-GNG run with the GNG settings:
  ``grow_eps_b``, ``grow_eps_n``, ``grow_max_age``, ``lam``, ``alpha``, ``decay``;
* batched GROWING (``growth="batch"``, beyond the thesis): ``batch_eps_b``, ``batch_eps_n``,
  ``grow_fraction``;
* the BC-GNG optax transformation: ``optimizer``, ``optimizer_params``, ``learning_rate``,
  ``schedule``, ``schedule_params``;
* ``exact_winners``: exact two-nearest search instead of the packed-key search (see
  :mod:`deformjax.gng.nearest`).
"""

from __future__ import annotations

import copy
import dataclasses
import numbers
from typing import Any

import numpy as np

METHODS = ("gng", "cgng", "bcgng")
GROWTHS = ("thesis", "batch")

# Section 3.3 (and DESIGN.md): GNG age 35, eps 0.1/0.005, alpha 0.5, d 0.9995, lambda 100
# (Fritzke's default; the thesis gives none); C-GNG age 2000, eps 0.1/0.005; BC-GNG age 2000,
# eps 0.4/0.01; sigma 4 x QE_max (towel 0.6 x QE_max). The iteration caps are not in the
# thesis (its loops run until QE <= QE_max): they bound a frame that cannot reach the target.
_THESIS: dict[str, dict[str, Any]] = {
    "gng": dict(eps_b=0.1, eps_n=0.005, max_age=35, sigma=0.0, max_iters=1000),
    "cgng": dict(eps_b=0.1, eps_n=0.005, max_age=2000, sigma=4.0, max_iters=20),
    "bcgng": dict(eps_b=0.4, eps_n=0.01, max_age=2000, sigma=4.0, max_iters=100),
}
METHOD_FIELDS = tuple(_THESIS["bcgng"])  # the fields whose default depends on the method

# Section 3.3: "the distribution of the towel tends to include more outliers", so C-GNG and
# BC-GNG weight far samples down harder there (sigma 0.6 x QE_max instead of 4). The objects of
# the thesis (``deformjax.sim.OBJECTS``); only the towel has settings of its own.
OBJECT_SETTINGS: dict[str, dict[str, Any]] = {
    "ball": {},
    "large_sponge": {},
    "small_sponge": {},
    "towel": dict(sigma=0.6),
    "toy": {},
}
OBJECTS = tuple(OBJECT_SETTINGS)


def thesis_value(method: str, object_name: str | None, name: str) -> Any:
    """The thesis value of the per-method field ``name`` for ``method`` tracking ``object_name``.

    The per-object settings belong to the outlier weight of C-GNG and BC-GNG (Eq. 3.2-3.3); GNG
    has none (its sigma stays 0 for every object).
    """
    value = _THESIS[method][name]
    if object_name is not None and method != "gng":
        value = OBJECT_SETTINGS[object_name].get(name, value)
    return value


def _is_int(value) -> bool:
    """Whether ``value`` is an integer (a bool is not: ``max_iters=True`` is a mistake)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class Config:
    """Settings of one GNG variant (SI units; distances in the points' unit, m for RGB-D clouds).

    Attributes:
      method: ``"gng"`` (Alg. 1-3, retrained from scratch every frame), ``"cgng"`` (Alg. 4, online
        continual with the outlier weight of Eq. 3.2-3.4) or ``"bcgng"`` (Alg. 5, batch continual,
        Eq. 3.5-3.7).
      object_name: the object tracked (one of ``OBJECTS``), for the thesis' per-object settings:
        the towel's ``sigma`` is 0.6 for C-GNG and BC-GNG. ``None``: any other object, or one
        the thesis did not track. Not compared or hashed (it only decides the values of the
        fields left out, when the Config is made or replaced).
      capacity: M, the number of node slots. Growth stops there and the info says ``saturated``.
      qe_max: QE_max of Eq. 3.1, the stopping criterion (m).
      eps_b, eps_n: learning rates of the closest node and of its neighbours (Alg. 2 III-IV,
        Eq. 3.4 and 3.7) for this method's ADAPTATION. ``None``: the method's thesis value (so
        are ``max_age``, ``sigma`` and ``max_iters``; see the module docstring).
      max_age: a_max, edges older than this are removed (Alg. 2 VII).
      lam: lambda, samples between two GROWING steps (Alg. 1); also the block size in which online
        samples are drawn.
      alpha: GROWING scales the errors of f1 and f2 by alpha (Fritzke's GNG; Alg. 3 omits it).
      decay: d, every sample multiplies all errors by d (Fritzke's GNG).
      sigma: the outlier kernel's standard deviation as a multiple of ``qe_max`` (Eq. 3.2-3.3);
        0 switches the weight off (plain GNG).
      growth: ``"thesis"`` (Alg. 1-3, one node per lambda samples) or ``"batch"`` (several nodes
        per batch iteration at the highest-error nodes; see :mod:`deformjax.gng.growing`).
      min_iters, max_iters: each frame runs ADAPTATION at least ``min_iters`` and at most
        ``max_iters`` times, stopping as soon as QE <= QE_max. An iteration is one pass over the
        frame's valid points for C-GNG (Alg. 4), one batch update for BC-GNG (Alg. 5) and one
        block of ``lam`` samples followed by GROWING for GNG (Alg. 1, with QE checked after every
        GROWING step). ``min_iters=0`` is the thesis: Algorithms 4-5 test QE before the first
        ADAPTATION, so a frame whose QE is already within QE_max leaves the graph as it is.
        ``min_iters >= 1`` departs from it (beyond the thesis): every frame adapts, so the graph
        follows motion smaller than QE_max, and on a resting object creeps toward where
        ADAPTATION puts it. The first-frame growth of C-GNG/BC-GNG is not bound by
        ``min_iters`` (it stops at QE_max), so on frame 1 a large ``min_iters`` settles the
        grown graph. ``max_iters`` is not in the thesis (see ``_THESIS``).
      settle_iters: beyond the thesis (0 = off, the thesis): C-GNG/BC-GNG run at least this many
        ADAPTATION iterations on frame 1 after its growth, so the grown graph settles before
        tracking starts. The growth stops as soon as QE <= QE_max, with the nodes short of where
        ADAPTATION puts them; every later ADAPTATION moves them on toward it (each frame with
        ``min_iters >= 1``, else each frame whose QE exceeds QE_max), which a dynamics model then
        sees as motion of a resting object. BC-GNG's batch ADAPTATION is deterministic and
        converges within a few hundred iterations on the synthetic sponge (how far the graph
        creeps with and without settling: ``docs/dynamics_experiments.md``).
      converge_tol: ADAPTATION also stops once one iteration moves the nodes by less than
        ``converge_tol x qe_max`` (root mean square over the active nodes): the update has
        converged, and more iterations cannot bring QE to QE_max (a graph at capacity that is
        too coarse for QE_max, a frame whose QE_max is out of reach). Beyond the thesis, whose
        ``while QE > QE_max`` never ends there; 0 turns it off (only ``max_iters`` stops).
        ``min_iters`` still comes first.
      grow_max_iters: cap on the first-frame growth iterations of C-GNG/BC-GNG (blocks of ``lam``
        samples for ``growth="thesis"``, batch iterations for ``"batch"``).
      grow_eps_b, grow_eps_n, grow_max_age: the GNG settings C-GNG and BC-GNG grow frame 1 with
        (Algorithms 4 and 5, line 2). For ``method="gng"`` the method's own ``eps_b`` etc. are used.
      batch_eps_b, batch_eps_n: learning rates of the batch update used inside batched GROWING.
      grow_fraction: batched GROWING inserts at most this fraction of the active nodes per
        iteration.
      batch_adapt_iters: batch updates before each batched-GROWING insertion.
      optimizer, optimizer_params: name of an optax optimizer (``optax.<name>(learning_rate,
        **params)``) that applies BC-GNG's displacement as a pseudo-gradient; ``("sgd", ())`` with
        ``learning_rate=1`` is Eq. 3.7 exactly.
      learning_rate: the optimizer's learning rate (the initial value when a schedule is named).
      schedule, schedule_params: ``"constant"`` or the name of an optax schedule built as
        ``optax.<name>(init_value=learning_rate, **params)``, e.g. ``"exponential_decay"`` with
        ``(("transition_steps", 5), ("decay_rate", 0.5))`` (Section 3.3.1). The optimizer state is
        re-initialised at the start of every frame, so a schedule runs over a frame's iterations.
      exact_winners: use the exact two-nearest search (slower) instead of the packed-key search.
    """

    method: str = "bcgng"
    object_name: str | None = dataclasses.field(default=None, compare=False)
    capacity: int = 128
    qe_max: float = 0.005
    eps_b: float | None = None
    eps_n: float | None = None
    max_age: int | None = None
    lam: int = 100
    alpha: float = 0.5
    decay: float = 0.9995
    sigma: float | None = None
    growth: str = "thesis"
    min_iters: int = 0
    max_iters: int | None = None
    settle_iters: int = 0
    converge_tol: float = 0.01
    grow_max_iters: int = 2000
    grow_eps_b: float = 0.1
    grow_eps_n: float = 0.005
    grow_max_age: int = 35
    batch_eps_b: float = 1.0
    batch_eps_n: float = 0.01
    grow_fraction: float = 0.25
    batch_adapt_iters: int = 1
    optimizer: str = "sgd"
    optimizer_params: tuple = ()
    learning_rate: float = 1.0
    schedule: str = "constant"
    schedule_params: tuple = ()
    exact_winners: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"Config.method must be one of {METHODS}, got {self.method!r}")
        if self.object_name is not None and self.object_name not in OBJECTS:
            raise ValueError(
                f"Config.object_name must be one of {OBJECTS} (the thesis' objects) or None "
                f"(the method's default settings), got {self.object_name!r}"
            )
        derived = tuple(name for name in METHOD_FIELDS if getattr(self, name) is None)
        for name in derived:
            object.__setattr__(self, name, thesis_value(self.method, self.object_name, name))
        object.__setattr__(self, "_derived", derived)  # not a field: no eq, hash or repr
        if self.growth not in GROWTHS:
            raise ValueError(f"Config.growth must be one of {GROWTHS}, got {self.growth!r}")
        if not _is_int(self.capacity) or self.capacity < 3:
            raise ValueError(
                f"Config.capacity must be an integer >= 3 (node slots), got {self.capacity!r}"
            )
        for name in (
            "capacity",
            "max_age",
            "grow_max_age",
            "lam",
            "max_iters",
            "grow_max_iters",
            "batch_adapt_iters",
            "min_iters",
            "settle_iters",
        ):
            value = getattr(self, name)
            if isinstance(value, float) and value.is_integer():
                object.__setattr__(self, name, int(value))  # 128.0 -> 128: used as array sizes
        if not self.qe_max > 0:
            raise ValueError(f"Config.qe_max must be > 0 (a distance, m), got {self.qe_max!r}")
        for name in ("eps_b", "eps_n", "grow_eps_b", "grow_eps_n", "batch_eps_b", "batch_eps_n"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"Config.{name} must be a learning rate in [0, 1], got {value!r}")
        for name in (
            "max_age",
            "grow_max_age",
            "lam",
            "max_iters",
            "grow_max_iters",
            "batch_adapt_iters",
        ):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"Config.{name} must be an integer >= 1, got {value!r}")
        if not _is_int(self.min_iters) or not 0 <= self.min_iters <= self.max_iters:
            raise ValueError(
                f"Config.min_iters must be an integer in [0, max_iters], got {self.min_iters!r}"
            )
        if not _is_int(self.settle_iters) or self.settle_iters < 0:
            raise ValueError(
                f"Config.settle_iters must be an integer >= 0 (0 = off), got {self.settle_iters!r}"
            )
        if not self.converge_tol >= 0:
            raise ValueError(
                f"Config.converge_tol must be >= 0 (a multiple of qe_max; 0 = off), "
                f"got {self.converge_tol!r}"
            )
        if not 0.0 < self.alpha <= 1.0 or not 0.0 < self.decay <= 1.0:
            raise ValueError(
                f"Config.alpha and Config.decay must be in (0, 1], got {self.alpha!r}, "
                f"{self.decay!r}"
            )
        if not self.sigma >= 0:
            raise ValueError(
                f"Config.sigma must be >= 0 (a multiple of qe_max; 0 = no outlier weight), "
                f"got {self.sigma!r}"
            )
        if not 0.0 < self.grow_fraction <= 1.0:
            raise ValueError(f"Config.grow_fraction must be in (0, 1], got {self.grow_fraction!r}")
        if not 0.0 < self.learning_rate < float("inf"):
            raise ValueError(
                f"Config.learning_rate must be a finite number > 0, got {self.learning_rate!r}"
            )
        for name in ("optimizer_params", "schedule_params"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or not all(
                isinstance(p, tuple) and len(p) == 2 for p in value
            ):
                raise ValueError(
                    f"Config.{name} must be a tuple of (name, value) pairs, got {value!r}"
                )
        try:
            hash(self)  # every field must be hashable (Config is a static jit argument)
        except TypeError as exc:
            raise TypeError(
                f"every Config field must be hashable (Config is a static jit argument): "
                f"use tuples, not lists or dicts ({exc})"
            ) from exc

    @classmethod
    def thesis(cls, method: str, **overrides) -> Config:
        """The Section 3.3 settings of ``method`` ("gng", "cgng", "bcgng"), then ``overrides``.

        C-GNG and BC-GNG carry the GNG settings (``grow_*``, ``lam``, ``alpha``, ``decay``) for the
        growth of frame 1. Per-object settings come with ``object_name``:
        ``Config.thesis("bcgng", object_name="towel")`` has ``sigma=0.6``. The same as
        ``Config(method=method, **overrides)``, with the unknown field named.
        """
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise TypeError(
                f"unknown Config field(s) {sorted(unknown)}; fields: "
                f"{[f.name for f in dataclasses.fields(cls)]}"
            )
        return cls(method=method, **overrides)

    def replace(self, **changes) -> Config:
        """A copy with ``changes`` applied (validated).

        Each per-method field (``METHOD_FIELDS``) not named in ``changes`` that was left out
        (``None``) when this config was made follows ``method`` and ``object_name``: it takes the
        thesis value of the new method and object; one that was given keeps its value.
        (``dataclasses.replace`` copies every field as it is: use this method.) A config whose
        QE_max is traced (:meth:`with_traced_qe_max`) stays traced; the fields its traced lengths
        are made from cannot change there.
        """
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TypeError(f"unknown Config field(s) {sorted(unknown)}")
        for name in self._derived:
            changes.setdefault(name, None)  # resolved by __post_init__ for the new method/object
        traced = self.__dict__.get("_traced_qe")
        if traced is None:
            return dataclasses.replace(self, **changes)
        if changes.get("qe_max") is not None:
            raise ValueError("Config.replace: qe_max cannot change where it is traced")
        new = dataclasses.replace(self, qe_max=1.0, **changes)
        if (new.sigma, new.converge_tol) != (self.sigma, self.converge_tol):
            raise ValueError(
                "Config.replace: sigma and converge_tol cannot change where qe_max is traced "
                "(the traced lengths are made from them)"
            )
        return new.with_traced_qe_max(**traced)

    @property
    def sigma_m(self):
        """Eq. 3.2-3.3's kernel sigma in the points' unit, ``sigma x qe_max``; the Python float
        0.0 when ``sigma`` is 0 (no outlier weight, a branch decided at trace time)."""
        if self.sigma == 0:
            return 0.0
        return self._traced("sigma_m", self.sigma * self.qe_max)

    @property
    def outlier_inv_two_var(self):
        """1 / (2 :attr:`sigma_m` squared), Eq. 3.3's kernel, where ``qe_max`` is traced
        (:meth:`with_traced_qe_max`); None otherwise (the kernel divides by the constant)."""
        return self._traced("inv_two_var", None)

    @property
    def converge_m(self):
        """The update's convergence tolerance in the points' unit, ``converge_tol x qe_max``."""
        return self._traced("converge_m", self.converge_tol * self.qe_max)

    def _traced(self, name: str, default):
        traced = self.__dict__.get("_traced_qe")
        return default if traced is None else traced[name]

    def qe_scalars(self) -> dict[str, np.float32]:
        """``qe_max`` and the lengths made from it (:attr:`sigma_m`, :attr:`outlier_inv_two_var`,
        :attr:`converge_m`), each computed in float64 and rounded once to float32, as XLA makes
        the constants of a program compiled for this Config (a division by a constant becomes a
        product with its float32 reciprocal)."""
        sigma_m = self.sigma * self.qe_max
        return {
            "qe_max": np.float32(self.qe_max),
            "sigma_m": np.float32(sigma_m),
            # unused where sigma is 0 (no outlier weight): 0, not a division by zero
            "inv_two_var": np.float32(1.0) / np.float32(2.0 * sigma_m * sigma_m)
            if sigma_m > 0
            else np.float32(0.0),
            "converge_m": np.float32(self.converge_tol * self.qe_max),
        }

    def with_traced_qe_max(self, qe_max, sigma_m, inv_two_var, converge_m) -> Config:
        """A copy whose ``qe_max``, :attr:`sigma_m`, :attr:`outlier_inv_two_var` and
        :attr:`converge_m` are the values given (traced scalars inside ``jax.jit``, from
        :meth:`qe_scalars` outside), unvalidated: for the jitted entry points, which compile one
        program per Config up to its QE_max (:func:`deformjax.gng.api._jit_over_qe`). Not
        hashable once traced."""
        traced = copy.copy(self)
        object.__setattr__(traced, "qe_max", qe_max)
        scalars = dict(
            qe_max=qe_max, sigma_m=sigma_m, inv_two_var=inv_two_var, converge_m=converge_m
        )
        object.__setattr__(traced, "_traced_qe", scalars)
        return traced

    @property
    def growth_settings(self) -> tuple[float, float, int]:
        """(eps_b, eps_n, max_age) of the GNG that grows a graph from scratch (Alg. 1-3)."""
        if self.method == "gng":
            return self.eps_b, self.eps_n, self.max_age
        return self.grow_eps_b, self.grow_eps_n, self.grow_max_age

    def optimizer_transform(self):
        """The optax ``GradientTransformation`` that applies BC-GNG's Eq. 3.7 displacement."""
        import optax

        if self.schedule == "constant":
            lr = self.learning_rate
        else:
            make_schedule = getattr(optax, self.schedule, None)
            if make_schedule is None:
                raise ValueError(f"Config.schedule {self.schedule!r} is not an optax schedule")
            lr = make_schedule(init_value=self.learning_rate, **dict(self.schedule_params))
        make_opt = getattr(optax, self.optimizer, None)
        if make_opt is None:
            raise ValueError(f"Config.optimizer {self.optimizer!r} is not an optax optimizer")
        return make_opt(learning_rate=lr, **dict(self.optimizer_params))
