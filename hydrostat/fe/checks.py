"""Physical plausibility checks of a model (and of a task on it).

A model can parse cleanly and still be physically wrong: two elements filling
the same space, a mesh in two pieces, a body that floats free, one element or
fibre far larger than the rest, muscles of 10¹² N, a target a metre from a
7 cm tongue. Each check here returns a :class:`Check` (``pass``, ``warn`` or
``fail``) that names the offending item; :func:`require_plausible` raises a
:class:`~hydrostat.errors.ModelError` listing every failure. ``hydrostat
show`` prints all of them.

Thresholds (stated so a refusal can be argued with):

* sizes: an element's mean edge length, or a fibre segment's rest length, is an
  outlier when its logarithm lies more than ``SIZE_K`` robust standard
  deviations from the model's median, σ̂ = 1.4826 · MAD of the logs, with σ̂ at
  least ``SIZE_MIN_SIGMA`` (so a perfectly uniform mesh does not flag a
  factor-1.1 variation): with the defaults, a factor of
  exp(8 · max(σ̂, 0.17)) ≥ 3.9 away from the median;
* group maximum forces: a warning outside [``FORCE_WARN_LOW``,
  ``FORCE_WARN_HIGH``] N (the tongue's groups are 4.5–65 N, the strongest
  human muscles a few kN), an error above ``FORCE_HARD_MAX`` N, or when every
  group has zero force;
* targets: a target may move at most ``TARGET_REACH`` × the model's size (the
  diagonal of its bounding box) from its node's rest position.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import ModelError

SIZE_K = 8.0
SIZE_MIN_SIGMA = 0.17
FORCE_WARN_LOW, FORCE_WARN_HIGH, FORCE_HARD_MAX = 1e-3, 5e3, 1e5
TARGET_REACH = 1.0


@dataclass(frozen=True)
class Check:
    name: str
    status: str
    """'pass', 'warn' or 'fail'."""
    message: str

    def line(self) -> str:
        return f"[{self.status.upper():4}] {self.name}: {self.message}"


def _robust_outliers(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Indices of outliers of ``values`` (> 0) in log space, the median and the allowed factor."""
    logs = np.log(values)
    med = float(np.median(logs))
    sigma = max(1.4826 * float(np.median(np.abs(logs - med))), SIZE_MIN_SIGMA)
    bad = np.flatnonzero(np.abs(logs - med) > SIZE_K * sigma)
    return bad, float(np.exp(med)), float(np.exp(SIZE_K * sigma))


def check_duplicates(model) -> Check:
    mesh = model.mesh
    keys = np.sort(mesh.elements, axis=1)
    _, first, inv, counts = np.unique(keys, axis=0, return_index=True, return_inverse=True, return_counts=True)
    dup = np.flatnonzero(counts[inv.ravel()] > 1)
    if len(dup):
        e = int(dup[0])
        other = int(first[inv.ravel()[e]])
        if other == e:
            other = int(next(i for i in dup if i != e and inv.ravel()[i] == inv.ravel()[e]))
        return Check("duplicate elements", "fail",
                     f"elements {mesh.element_name(other)} and {mesh.element_name(e)} have the same corner set "
                     f"{sorted(mesh.elements[e].tolist())} ({len(dup)} elements in such pairs): they fill the same space")
    return Check("duplicate elements", "pass", f"all {mesh.n_elements} elements have distinct corner sets")


def check_connected(model) -> Check:
    mesh = model.mesh
    n, el = mesh.n_nodes, mesh.elements
    rows = np.repeat(np.arange(len(el)), 8)
    inc = sp.csr_matrix((np.ones(el.size), (rows, el.ravel())), shape=(len(el), n))
    adj = (inc.T @ inc).tocsr()
    used = mesh.nodes_in_elements()
    k, labels = connected_components(adj[used][:, used], directed=False)
    if k > 1:
        idx = np.flatnonzero(used)
        sizes = np.bincount(labels)
        small = int(np.argmin(sizes))
        node = int(idx[np.flatnonzero(labels == small)[0]])
        return Check("one connected piece", "fail",
                     f"the mesh falls into {k} pieces (sizes {sorted(sizes.tolist(), reverse=True)[:5]} nodes); "
                     f"node {mesh.node_name(node)} lies in a piece of {int(sizes[small])} nodes")
    return Check("one connected piece", "pass", f"{int(used.sum())} nodes in one piece")


def check_fixed(model, allow_free: bool = False) -> Check:
    """No fixed node, or fixed nodes all on one line (a rotation about it is free)."""
    mesh = model.mesh
    used = mesh.nodes_in_elements()
    fixed = np.asarray(model.fixed_nodes, dtype=np.int64)
    fixed = fixed[used[fixed]] if len(fixed) else fixed
    status = "warn" if allow_free else "fail"
    if len(fixed) == 0:
        return Check("fixed nodes", status, "no node of the mesh is fixed: the body can translate and rotate "
                                            "freely (attachments missing?)" + (" — allowed" if allow_free else ""))
    x = mesh.nodes[fixed]
    scale = float(np.ptp(mesh.nodes[used], axis=0).max())
    sv = np.linalg.svd(x - x.mean(axis=0), compute_uv=False) if len(fixed) > 1 else np.zeros(3)
    rank = int((sv > 1e-6 * scale * max(1.0, np.sqrt(len(fixed)))).sum())
    if rank < 2:
        return Check("fixed nodes", status,
                     f"the {len(fixed)} fixed node(s) of the mesh lie on one {'point' if rank == 0 else 'line'}: "
                     "a rigid-body rotation is left free" + (" — allowed" if allow_free else ""))
    return Check("fixed nodes", "pass", f"{len(fixed)} fixed nodes of the mesh, spanning a {'plane' if rank == 2 else 'volume'}")


def check_element_sizes(model) -> Check:
    mesh = model.mesh
    size = mesh.edge_length_scale()
    bad, med, factor = _robust_outliers(size)
    rule = f"median {med * 1e3:.3g} mm, allowed within a factor {factor:.3g}"
    if len(bad):
        e = int(bad[np.argmax(np.abs(np.log(size[bad] / med)))])
        return Check("element sizes", "fail",
                     f"element {mesh.element_name(e)} has mean edge {size[e] * 1e3:.4g} mm ({len(bad)} outlier(s); {rule}): "
                     "a misplaced node?")
    return Check("element sizes", "pass", rule)


def check_fibre_lengths(model) -> Check:
    if not model.muscles.groups:
        return Check("fibre lengths", "pass", "no fibres")
    seg = model.muscles.segments(model.mesh)
    L = np.asarray(seg.rest_length, dtype=float)
    if (L <= 0).any():
        i = int(np.flatnonzero(L <= 0)[0])
        return Check("fibre lengths", "fail", f"fibre segment {i} has zero rest length")
    bad, med, factor = _robust_outliers(L)
    rule = f"median {med * 1e3:.3g} mm, allowed within a factor {factor:.3g}"
    if len(bad):
        i = int(bad[np.argmax(np.abs(np.log(L[bad] / med)))])
        where = _segment_name(model, i)
        return Check("fibre lengths", "fail", f"{where} has rest length {L[i] * 1e3:.4g} mm "
                                              f"({len(bad)} outlier(s); {rule})")
    return Check("fibre lengths", "pass", rule)


def _segment_name(model, i: int) -> str:
    k = i
    for g in model.muscles.groups:
        for j, f in enumerate(g.fascicles):
            if k < len(f) - 1:
                a, b = int(f[k]), int(f[k + 1])
                return (f"segment {k} of fascicle {j} of group {g.name} (nodes {model.mesh.node_name(a)}–"
                        f"{model.mesh.node_name(b)})")
            k -= len(f) - 1
    return f"fibre segment {i}"


def check_forces(model) -> Check:
    groups = model.muscles.groups
    if not groups:
        return Check("maximum forces", "pass", "no muscles")
    F = np.array([g.max_force for g in groups], dtype=float)
    rng = f"plausible {FORCE_WARN_LOW:g}–{FORCE_WARN_HIGH:g} N, hard limit {FORCE_HARD_MAX:g} N"
    if (F > FORCE_HARD_MAX).any():
        g = groups[int(np.argmax(F))]
        return Check("maximum forces", "fail", f"group {g.name} has F_max = {g.max_force:.4g} N ({rng})")
    if not (F > 0).any():
        return Check("maximum forces", "fail", f"every group has F_max = 0 N: no muscle can move the model ({rng})")
    odd = [g for g in groups if not (FORCE_WARN_LOW <= g.max_force <= FORCE_WARN_HIGH)]
    if odd:
        return Check("maximum forces", "warn", ", ".join(f"{g.name} {g.max_force:.4g} N" for g in odd[:5])
                     + f"{' …' if len(odd) > 5 else ''} outside the {rng}")
    return Check("maximum forces", "pass", f"{F.min():.3g}–{F.max():.3g} N ({rng})")


def model_size(model) -> float:
    """Diagonal of the bounding box of the nodes in elements, m."""
    x = model.mesh.nodes[model.mesh.nodes_in_elements()]
    return float(np.linalg.norm(np.ptp(x, axis=0)))


def check_task(model, task, times=None) -> Check:
    """Targets farther than ``TARGET_REACH`` × the model's size from their node's rest position."""
    size = model_size(model)
    nodes = np.asarray(task.nodes, dtype=np.int64)
    ts = np.asarray(getattr(task, "times", None) if times is None else times, dtype=float)
    if ts.ndim != 1 or not len(ts):
        ts = np.linspace(0.0, float(task.duration), 21)
    # a task of material points (markers) knows their rest positions; node tasks are at their nodes
    rest = task.rest_positions(model) if callable(getattr(task, "rest_positions", None)) else model.mesh.nodes[nodes]
    worst, where = 0.0, (0.0, 0)
    for t in ts:
        p = np.asarray(task.position(float(t)), dtype=float).reshape(len(nodes), 3)
        if not np.isfinite(p).all():
            return Check("target reach", "fail", f"task {task.name}: the target is not finite at t = {t:g} s")
        d = np.linalg.norm(p - rest, axis=1)
        if d.max() > worst:
            worst, where = float(d.max()), (float(t), int(np.argmax(d)))
    rule = f"allowed {TARGET_REACH:g} × model size {size * 1e3:.3g} mm"
    if worst > TARGET_REACH * size:
        t, j = where
        point = f"node {model.mesh.node_name(int(nodes[j]))}" if nodes[j] < model.mesh.n_nodes else \
            f"marker {getattr(task, 'markers', [None] * (j + 1))[j].name if hasattr(task, 'markers') else j}"
        return Check("target reach", "fail", f"task {task.name}: target of {point} "
                                             f"is {worst * 1e3:.4g} mm from its rest position at t = {t:g} s ({rule})")
    return Check("target reach", "pass", f"task {task.name}: farthest target {worst * 1e3:.3g} mm ({rule})")


def check_model(model, allow_free: bool = False) -> list[Check]:
    return [check_duplicates(model), check_connected(model), check_fixed(model, allow_free),
            check_element_sizes(model), check_fibre_lengths(model), check_forces(model)]


def require_plausible(model, task=None, allow_free: bool = False, warn=None) -> list[Check]:
    """Run the checks; raise ModelError listing every failure, pass warnings to ``warn`` (default: warnings.warn)."""
    checks = check_model(model, allow_free)
    if task is not None:
        checks.append(check_task(model, task))
    fails = [c for c in checks if c.status == "fail"]
    if fails:
        raise ModelError(f"model {model.name} is not plausible: " + "; ".join(f"{c.name}: {c.message}" for c in fails)
                         + " (hydrostat show prints every check)")
    for c in checks:
        if c.status == "warn":
            if warn is None:
                import warnings

                warnings.warn(f"model {model.name}: {c.name}: {c.message}", stacklevel=2)
            else:
                warn(c)
    return checks
