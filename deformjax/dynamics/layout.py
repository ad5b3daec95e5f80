"""The settings of the graph state and its static layout (thesis Section 4.1).

How the file is organised:

* :class:`GraphConfig` -- the few settings a user chooses (contact radius, Savitzky-Golay window,
  history length), all defaults in one place; saved with every dataset and checkpoint.
* :class:`GraphLayout` -- what a compiled function needs to know about a graph and may not trace:
  the node rows (M object slots, then C contact nodes), the point dimension D, the history length
  H, the contact radius, and from them the node-feature layout. It is a frozen, hashable
  dataclass: a static argument of ``jax.jit`` (a :class:`~deformjax.dynamics.trajectory.
  Trajectory` carries it as static pytree metadata), never an array leaf.

Node rows of every graph: ``0..M-1`` the tracker's object slots (masked by its ``node_mask``),
``M..M+C-1`` the contact nodes (the thesis' 3 fingertips; one pusher for a finger pressing an
object), padded rows after that in a batch. Node features (Section 4.1, any D):
``[x(t) D, v(t) D, v(t-1) ... v(t-H) H x D, one-hot(object, contact) 2]`` = 2D + HD + 2
(the thesis: D = 3, H = 5 gives 23). The contact edges are the static candidate set "every contact
node -> every object slot", masked by the contact radius (:func:`contact_candidates`).

Departure from the thesis: D and C are free (the thesis has D = 3 and three fingertips); the radius
is in the track file's units (the thesis' 2.3 cm for metre tracks; for pixel tracks the file
states it, see :mod:`deformjax.tracks`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

THESIS_CONTACT_RADIUS_M = 0.023  # Section 4.1: a sphere of 2.3 cm on each fingertip marker
UNITS = ("m", "px")  # as deformjax.tracks.UNITS (this module imports nothing of the project)


@dataclasses.dataclass(frozen=True)
class GraphConfig:
    """Settings of the graph state (thesis Section 4.1 and 4.3).

    contact_radius: radius of the contact region around each contact node, in the track files'
      units. ``None`` (default): the track files' own ``contact_radius``, else the thesis' 2.3 cm
      for metre tracks (a pixel track must state its own). A dataset stores the resolved value.
    savgol_window / savgol_order: Savitzky-Golay window (frames) and polynomial order used to
      differentiate positions over time. The thesis names the filter but not its settings: 9 frames
      (0.3 s at 30 Hz) with a quadratic fit smooths the tracker's frame-to-frame jitter while
      keeping the squeeze's onset (the fingers ramp over ~50 waypoints).
    history: number of past velocities in the node state (thesis: 5).
    """

    contact_radius: float | None = None
    savgol_window: int = 9
    savgol_order: int = 2
    history: int = 5

    def __post_init__(self):
        if self.contact_radius is not None:
            r = float(self.contact_radius)
            if not np.isfinite(r) or r <= 0:
                raise ValueError(f"GraphConfig.contact_radius must be positive, got {r}")
            object.__setattr__(self, "contact_radius", r)

    @property
    def contact_radius_m(self) -> float:
        """The radius under the thesis' name: ``contact_radius``, or 2.3 cm where it is unset.
        In metres for metre tracks (the only kind the thesis has)."""
        return THESIS_CONTACT_RADIUS_M if self.contact_radius is None else self.contact_radius

    @property
    def num_features(self) -> int:
        """Node features for D = 3 (the thesis' 23 with H = 5); :attr:`GraphLayout.num_features`
        for any D."""
        return 3 + 3 + 3 * self.history + 2

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphConfig:
        """Also reads the files written before the radius took the tracks' units (key
        ``contact_radius_m``, metres)."""
        d = dict(d)
        if "contact_radius_m" in d:
            d.setdefault("contact_radius", d.pop("contact_radius_m"))
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class GraphLayout:
    """The static layout of every graph of a trajectory or dataset (module docstring).

    num_object: M object slots (rows 0..M-1). num_contact: C contact nodes (rows M..M+C-1).
    dim: point dimension D. history: H past velocities. contact_radius: in ``units``.
    units: ``"m"`` or ``"px"``, of positions (velocities: units per second). It changes no
    computation; it travels with the graphs so that every error reported says its unit.
    """

    num_object: int
    num_contact: int = 3
    dim: int = 3
    history: int = 5
    contact_radius: float = THESIS_CONTACT_RADIUS_M
    units: str = "m"

    def __post_init__(self):
        for name in ("num_object", "num_contact", "dim", "history"):
            object.__setattr__(self, name, int(getattr(self, name)))
        object.__setattr__(self, "contact_radius", float(self.contact_radius))
        if self.num_object < 1 or self.num_contact < 0 or self.dim < 1 or self.history < 0:
            raise ValueError(f"GraphLayout: counts out of range ({self})")
        if self.units not in UNITS:
            raise ValueError(f"GraphLayout.units must be one of {UNITS}, got {self.units!r}")

    @classmethod
    def of(
        cls, num_object: int, num_contact: int, dim: int, cfg: GraphConfig, units: str = "m"
    ) -> GraphLayout:
        """The layout of graphs built with ``cfg`` (its radius unset: the thesis' 2.3 cm)."""
        return cls(num_object, num_contact, dim, cfg.history, cfg.contact_radius_m, units)

    def with_settings(self, cfg: GraphConfig) -> GraphLayout:
        """This layout with ``cfg``'s history and, where ``cfg`` sets one, its contact radius."""
        radius = self.contact_radius if cfg.contact_radius is None else cfg.contact_radius
        return dataclasses.replace(self, history=cfg.history, contact_radius=radius)

    @property
    def num_nodes(self) -> int:
        """M + C rows of one graph."""
        return self.num_object + self.num_contact

    @property
    def num_features(self) -> int:
        """2D + HD + 2 (23 for the thesis' D = 3, H = 5)."""
        return 2 * self.dim + self.history * self.dim + 2

    @property
    def position(self) -> slice:
        """Columns of x(t) in the node features."""
        return slice(0, self.dim)

    @property
    def velocities(self) -> slice:
        """Columns of v(t), v(t-1), ..., v(t-H) (newest first) in the node features."""
        return slice(self.dim, self.dim * (self.history + 2))

    @property
    def kind(self) -> slice:
        """Columns of the one-hot (object, contact) attribute."""
        return slice(self.num_features - 2, self.num_features)

    @property
    def num_candidates(self) -> int:
        """C x M candidate contact edges."""
        return self.num_contact * self.num_object

    def contact_candidates(self) -> tuple[np.ndarray, np.ndarray]:
        """The static candidate set of contact edges: every contact node -> every object slot.

        Returns senders, receivers [C * M] (contact node c is row ``M + c``), contact-major.
        """
        c, i = np.meshgrid(np.arange(self.num_contact), np.arange(self.num_object), indexing="ij")
        senders = (self.num_object + c).reshape(-1).astype(np.int32)
        return senders, i.reshape(-1).astype(np.int32)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphLayout:
        return cls(**d)
