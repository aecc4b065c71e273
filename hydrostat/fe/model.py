"""The description of a finite-element muscular hydrostat (no solver in it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..errors import ModelError
from .forcelength import PassiveExponential
from .kernels import Incompressibility
from .materials import MooneyRivlin
from .mesh import HexMesh
from .muscles import MuscleSystem


@dataclass(frozen=True)
class RayleighDamping:
    """D = α M + β K (K: tissue tangent stiffness at the start of the step)."""

    alpha: float = 40.0
    """Mass-proportional coefficient α, 1/s."""
    beta: float = 0.03
    """Stiffness-proportional coefficient β, s."""

    def __post_init__(self):
        from ..validate import nonnegative

        object.__setattr__(self, "alpha", nonnegative("alpha", self.alpha, "mass-proportional Rayleigh damping α, 1/s",
                                                      maximum=1e6))
        object.__setattr__(self, "beta", nonnegative("beta", self.beta, "stiffness-proportional Rayleigh damping β, s",
                                                     maximum=1e3))


@dataclass
class Model:
    """A hydrostat: mesh, tissue, muscles, boundary conditions.

    Defaults are the paper's tongue tissue (SPEC §1). Lumped mass is the
    default: a diagonal M keeps the step matrix's pattern that of K, costs
    nothing to assemble, and for trilinear hexes the row-sum lumping is
    positive; use ``mass="consistent"`` to compare.
    """

    mesh: HexMesh
    """Hexahedral mesh (metres)."""
    material: MooneyRivlin = field(default_factory=MooneyRivlin)
    """Tissue constitutive law."""
    incompressibility: Incompressibility = field(default_factory=Incompressibility)
    """Hard constraints, soft bulk term, formulation."""
    density: float = 1040.0
    """Tissue density, kg/m³."""
    damping: RayleighDamping = field(default_factory=RayleighDamping)
    """Rayleigh damping coefficients."""
    mass: Literal["lumped", "consistent"] = "lumped"
    """Mass matrix type."""
    fixed_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Indices of non-dynamic (attached) nodes."""
    muscles: MuscleSystem = field(default_factory=MuscleSystem)
    """Muscle groups and exciters."""
    passive_fibres: PassiveExponential = field(default_factory=PassiveExponential)
    """Passive fibre curve (off by default: P1 = 0)."""
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Gravitational acceleration, m/s²; off in the reference tasks."""
    name: str = "model"
    """A label for summaries and file names."""
    node_sets: dict[str, np.ndarray] = field(default_factory=dict)
    """Named node sets, e.g. ``"tip"`` (target nodes) or ``"jaw"`` (attachments)."""
    source: dict = field(default_factory=dict, compare=False)
    """Where the model comes from: ``spec`` (as ``problems.get_model`` takes it, with the
    resolved data path), ``data_dir`` and ``files`` (file name → SHA-256) when read from files."""

    def __post_init__(self):
        fixed = np.unique(np.asarray(self.fixed_nodes, dtype=np.int64))
        bad = fixed[(fixed < 0) | (fixed >= self.mesh.n_nodes)]
        if len(bad):
            raise ModelError(
                f"fixed node index {int(bad[0])} is out of range: the mesh has nodes 0…{self.mesh.n_nodes - 1}"
            )
        self.fixed_nodes = fixed
        orphan = np.flatnonzero(~self.mesh.nodes_in_elements())
        loose = np.setdiff1d(orphan, fixed)
        if len(loose):
            raise ModelError(
                f"node {self.mesh.node_name(int(loose[0]))} belongs to no element and is not fixed: "
                "it would have no mass; add it to fixed_nodes"
            )
        if self.incompressibility.hard and len(fixed):
            is_fixed = np.zeros(self.mesh.n_nodes, dtype=bool)
            is_fixed[fixed] = True
            rigid = np.flatnonzero(is_fixed[self.mesh.elements].all(axis=1))
            if len(rigid):
                raise ModelError(
                    f"element {self.mesh.element_name(int(rigid[0]))} has all 8 nodes fixed "
                    f"({len(rigid)} such element(s)): its volume constraint would be an empty row; "
                    "free one of its nodes or use Incompressibility(hard=False)")
        for g in self.muscles.groups:
            if g.elements is not None and len(g.elements):
                els = np.asarray(g.elements)
                if els.min() < 0 or els.max() >= self.mesh.n_elements:
                    bad = int(els[(els < 0) | (els >= self.mesh.n_elements)][0])
                    raise ModelError(f"group {g.name} lists element index {bad}; the mesh has elements "
                                     f"0…{self.mesh.n_elements - 1}")
            for j, f in enumerate(g.fascicles):
                if f.min() < 0 or f.max() >= self.mesh.n_nodes:
                    bad = int(f[(f < 0) | (f >= self.mesh.n_nodes)][0])
                    raise ModelError(f"group {g.name}, fascicle {j} passes through node index {bad}; the mesh "
                                     f"has nodes 0…{self.mesh.n_nodes - 1}")
        from .. import validate as v

        self.density = v.positive("density", self.density, "tissue density, kg/m³", maximum=1e5)
        if not isinstance(self.damping, RayleighDamping):
            raise v.ParameterError("damping", self.damping, "a RayleighDamping", "Rayleigh damping coefficients")
        self.gravity = tuple(v.reals("gravity", self.gravity, "gravitational acceleration, m/s²",
                                     minimum=-1e3, maximum=1e3, shape=(3,)).tolist())
        if not np.isfinite(self.mesh.nodes).all():
            bad = int(np.flatnonzero(~np.isfinite(self.mesh.nodes).all(axis=1))[0])
            raise ModelError(f"node {self.mesh.node_name(bad)} has a non-finite coordinate")
        if self.mass not in ("lumped", "consistent"):
            raise ModelError(f"mass must be 'lumped' or 'consistent', got {self.mass!r}")

    @property
    def free_nodes(self) -> np.ndarray:
        return np.setdiff1d(np.arange(self.mesh.n_nodes), self.fixed_nodes)

    @property
    def n_dof(self) -> int:
        return 3 * len(self.free_nodes)

    @property
    def n_constraints(self) -> int:
        return self.mesh.n_elements if self.incompressibility.hard else 0

    @property
    def exciter_names(self) -> list[str]:
        return self.muscles.exciter_names
