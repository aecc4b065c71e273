"""Muscle groups, fascicles, fibre segments and exciters.

A *group* is a named set of fascicles with one maximum force; a *fascicle*
is a chain of mesh nodes; each consecutive node pair is a point-to-point
*segment* pulling its two nodes together with
F = F_max,seg · (a · f_L(l/l_opt) + f_P(l/l_opt)), l_opt = rest length.
An *exciter* is one activation that drives several groups, or chosen
fascicles of a group (a bilateral pair; the left half of SL).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import ModelError
from .mesh import HexMesh


@dataclass
class MuscleGroup:
    """One muscle group (e.g. ``GGP_L``)."""

    name: str
    """Group name, unique in the model."""
    fascicles: list[np.ndarray]
    """Node-index chains, each of length ≥ 2."""
    max_force: float
    """Group maximum force F_max in N (PCSA × specific tension)."""
    elements: np.ndarray | None = None
    """Elements of the group, used to distribute F_max over segments by volume (SPEC §1)."""

    def __post_init__(self):
        self.fascicles = [np.asarray(f, dtype=np.int64) for f in self.fascicles]
        for j, f in enumerate(self.fascicles):
            if f.ndim != 1 or len(f) < 2:
                raise ModelError(f"group {self.name}: fascicle {j} needs at least two nodes, got {f.tolist()}")
        if not np.isfinite(self.max_force) or self.max_force < 0:
            raise ModelError(f"group {self.name}: max_force must be finite and ≥ 0, got {self.max_force}")

    @property
    def n_segments(self) -> int:
        return sum(len(f) - 1 for f in self.fascicles)


@dataclass(frozen=True)
class Exciter:
    """One activation a_j driving ``targets``: (group name, fascicle indices or None = all)."""

    name: str
    targets: tuple[tuple[str, tuple[int, ...] | None], ...]

    @classmethod
    def of_groups(cls, name: str, *groups: str) -> "Exciter":
        return cls(name, tuple((g, None) for g in groups))


@dataclass
class Segments:
    """Flattened fibre segments of a model (S of them)."""

    nodes: np.ndarray
    """(S, 2) node indices (i, j)."""
    group: np.ndarray
    """(S,) index of the segment's group."""
    fascicle: np.ndarray
    """(S,) index of the fascicle within its group."""
    max_force: np.ndarray
    """(S,) F_max,seg in N."""
    rest_length: np.ndarray
    """(S,) l_opt in m."""

    def __len__(self) -> int:
        return len(self.nodes)


@dataclass
class MuscleSystem:
    """Groups and the exciters that drive them. Without exciters, one per group."""

    groups: list[MuscleGroup] = field(default_factory=list)
    exciters: list[Exciter] | None = None

    def __post_init__(self):
        names = [g.name for g in self.groups]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ModelError(f"duplicate muscle group names: {sorted(dup)}")
        if self.exciters is None:
            self.exciters = [Exciter.of_groups(g.name, g.name) for g in self.groups]
        ex_names = [e.name for e in self.exciters]
        dup = sorted({n for n in ex_names if ex_names.count(n) > 1})
        if dup:  # activations are stored and asked for by exciter name
            raise ModelError(f"duplicate exciter names: {dup}")
        n_fasc = dict(zip(names, (len(g.fascicles) for g in self.groups)))
        for ex in self.exciters:
            for g, fasc in ex.targets:
                if g not in names:
                    raise ModelError(f"exciter {ex.name} names unknown group {g!r}; groups are: {', '.join(names)}")
                bad = [int(j) for j in (fasc or ()) if not 0 <= j < n_fasc[g]]
                if bad:  # excitation_matrix would drive no segment for it, silently
                    raise ModelError(f"exciter {ex.name}: group {g} has {n_fasc[g]} fascicle(s) (0…{n_fasc[g] - 1}), "
                                     f"not fascicle {bad[0]}")

    @property
    def exciter_names(self) -> list[str]:
        return [e.name for e in self.exciters]

    def with_exciters(self, exciters: list[Exciter]) -> "MuscleSystem":
        return MuscleSystem(self.groups, exciters)

    def group(self, name: str) -> MuscleGroup:
        for g in self.groups:
            if g.name == name:
                return g
        raise ModelError(f"unknown muscle group {name!r}; groups are: {', '.join(g.name for g in self.groups)}")

    def segments(self, mesh: HexMesh, x: np.ndarray | None = None) -> Segments:
        """Flatten fascicles into segments and distribute each group's F_max (SPEC §1)."""
        x = mesh.nodes if x is None else x
        parts = []
        vol = mesh.element_volumes()
        for gi, g in enumerate(self.groups):
            for j, f in enumerate(g.fascicles):
                if f.min() < 0 or f.max() >= len(x):
                    bad = f[(f < 0) | (f >= len(x))][0]
                    raise ModelError(
                        f"group {g.name}, fascicle {j}: node index {int(bad)} is not in the mesh (0…{len(x) - 1})"
                    )
                seg = np.column_stack([f[:-1], f[1:]])
                parts.append((seg, gi, j))
        if not parts:
            e = np.zeros((0,), dtype=np.int64)
            return Segments(np.zeros((0, 2), dtype=np.int64), e, e, np.zeros(0), np.zeros(0))
        nodes = np.vstack([p[0] for p in parts])
        group = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
        fasc = np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
        length = np.linalg.norm(x[nodes[:, 1]] - x[nodes[:, 0]], axis=1)
        zero = np.flatnonzero(length <= 0)
        if len(zero):
            s = zero[0]
            raise ModelError(
                f"group {self.groups[group[s]].name}, fascicle {fasc[s]}: segment between nodes "
                f"{nodes[s].tolist()} has zero length"
            )
        fmax = np.zeros(len(nodes))
        for gi, g in enumerate(self.groups):
            sel = np.flatnonzero(group == gi)
            fmax[sel] = _distribute(mesh, vol, g, nodes[sel], fasc[sel])
        return Segments(nodes, group, fasc, fmax, length)

    def excitation_matrix(self, segments: Segments) -> sp.csr_matrix:
        """E (S, m): segment activations a_seg = E a from exciter activations a."""
        names = {g.name: i for i, g in enumerate(self.groups)}
        rows, cols = [], []
        for j, ex in enumerate(self.exciters):
            for gname, fasc in ex.targets:
                sel = segments.group == names[gname]
                if fasc is not None:
                    sel &= np.isin(segments.fascicle, np.asarray(fasc))
                idx = np.flatnonzero(sel)
                rows.append(idx)
                cols.append(np.full(len(idx), j))
        r = np.concatenate(rows) if rows else np.zeros(0, dtype=int)
        c = np.concatenate(cols) if cols else np.zeros(0, dtype=int)
        E = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(len(segments), len(self.exciters)))
        E.sum_duplicates()
        E.data[:] = np.minimum(E.data, 1.0)  # an exciter naming a fascicle twice drives it once
        return E


def _distribute(mesh: HexMesh, vol: np.ndarray, g: MuscleGroup, seg: np.ndarray, fasc: np.ndarray) -> np.ndarray:
    """Per-segment F_max of one group, SPEC §1.

    Weight = total volume of the group's elements that contain both end
    nodes; if none does, the mean volume of the group's elements around the
    first node; without group elements (or all weights zero), uniform. Then
    scale so that Σ over fascicles of the fascicle's largest segment force
    equals the group force.
    """
    weight = np.ones(len(seg))
    if g.elements is not None and len(g.elements):
        els = np.asarray(g.elements)
        conn = mesh.elements[els]  # (eg, 8)
        gv = vol[els]
        has_i = (conn[None, :, :] == seg[:, 0, None, None]).any(axis=2)  # (s, eg)
        has_j = (conn[None, :, :] == seg[:, 1, None, None]).any(axis=2)
        both = has_i & has_j
        w_both = both.astype(float) @ gv
        n_i = has_i.sum(axis=1)
        w_first = np.where(n_i > 0, (has_i.astype(float) @ gv) / np.maximum(n_i, 1), 0.0)
        weight = np.where(w_both > 0, w_both, w_first)
        if not (weight > 0).any():
            weight = np.ones(len(seg))
    peak = np.zeros(fasc.max() + 1)
    np.maximum.at(peak, fasc, weight)
    total = peak.sum()
    return weight * (g.max_force / total) if total > 0 else np.zeros(len(seg))
