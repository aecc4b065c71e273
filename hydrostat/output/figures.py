"""Figures of a tracking run: tip tracking, activations, posture, movement, peak-activation table.

The paper judges a run by four pictures, and these functions draw them from
a :class:`~hydrostat.output.run.RunRecord` alone (plus the model, for the
geometry), so that a finished or reloaded run can be looked at without
re-simulating it:

* :func:`tip_tracking_figure`: target (dashed) and actual (solid) tip
  position per axis over time, mean over the target nodes, and the RMS
  tracking error — does the tongue follow?
* :func:`activations_figure`: every exciter's activation over time,
  coloured by muscle as in the model pictures (:func:`hydrostat.output.plot.group_colour`)
  — which muscles does it use, and when?
* :func:`posture_figure` / :func:`animate`: lateral and frontal views of the
  deformed body over its rest outline, fibres coloured by their activation,
  target positions (crosses) and actual positions (dots) of the tip nodes.
* :func:`peak_activation_table`: the paper's Fig. 2, peak activation (%) of
  the eleven muscles per task, left and right apart for unilateral runs.

Coordinates are drawn in mm and activations in %, the units of the paper.
Only :class:`matplotlib.figure.Figure` is used, never pyplot, so drawing
works without a display, with the Agg backend and in threads
(:mod:`hydrostat.output.plot` does the same).
"""
from __future__ import annotations

import os
import tempfile
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from matplotlib import colormaps, rc_context
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ..errors import HydrostatError
from .io import publish, save_figure
from ..fe.model import Model
from .plot import GOAL_STYLE, MESH_EDGE, MESH_FACE, group_colour
from .summary import base_group_name

if TYPE_CHECKING:  # the run module pulls in CasADi; a figure of a saved run does not need it
    from .run import RunRecord

#: the eleven tongue muscles in the paper's order (columns of its Fig. 2)
MUSCLE_ORDER: tuple[str, ...] = ("GGP", "GGM", "GGA", "STY", "GH", "MH", "HG", "VERT", "TRANS", "IL", "SL")

#: an exciter whose activation never exceeds this (a fraction) counts as inactive
INACTIVE_BELOW = 0.01

TARGET_COLOUR = "#222222"
ACTUAL_COLOUR = "#1f77b4"
ERROR_COLOUR = "#c0392b"
INACTIVE_COLOUR = "#c8c8c8"
REST_STYLE = dict(colors="#555555", linewidths=0.9, linestyles=(0, (4, 2.5)))
OUTLINE_STYLE = dict(colors="#6f6f6f", linewidths=0.8)
ACTUAL_STYLE = dict(marker="o", markerfacecolor="#ffd400", markeredgecolor="black", markeredgewidth=0.6,
                    markersize=4.0, linestyle="none")
#: fibre activation colours: dark (idle) to bright (fully active), readable on the light grey surface
FIBRE_CMAP = "viridis"
#: millimetres per metre: the figures draw positions in mm
MM_PER_M = 1e3
_AXES = "xyz"


# -- record helpers ------------------------------------------------------------------------
def _row_axes(labels: Sequence[str]) -> dict[str, np.ndarray]:
    """Row indices per measured direction, from labels such as ``"338.x"`` (x, y, z first, then others)."""
    groups: dict[str, list[int]] = {}
    for r, label in enumerate(labels):
        groups.setdefault(label.rsplit(".", 1)[-1] if "." in label else "value", []).append(r)
    order = [a for a in _AXES if a in groups] + sorted(a for a in groups if a not in _AXES)
    return {a: np.asarray(groups[a], dtype=np.int64) for a in order}


def _check_record(record: RunRecord) -> None:
    if not record.times:
        raise HydrostatError(f"run {record.task} on {record.model} holds no states: nothing to draw")


def _step_index(record: RunRecord, step: int) -> int:
    """Python-style index into the record's times (−1: the last)."""
    n = len(record.times)
    i = int(step)
    if not -n <= i < n:
        raise HydrostatError(f"step {step} is outside the run: it has states 0…{n - 1} (or −{n}…−1)")
    return i % n


def _activation_at(record: RunRecord, i: int) -> np.ndarray:
    """Exciter activations that brought the body to state ``i``: those of step i − 1 (zero at the start)."""
    m = len(record.exciter_names)
    return np.asarray(record.activations[i - 1], dtype=float) if i > 0 else np.zeros(m)


def _markers(record: RunRecord, x: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Target and actual 3-D positions (n, 3) of the distinct target nodes at state ``i``.

    The actual position is the node's position; the target replaces the
    coordinates the record tracks (rows ``<node>.x`` / ``.y`` / ``.z``), so a
    node tracked along some axes only keeps its actual value along the others.
    """
    nodes = np.asarray(record.target_nodes, dtype=np.int64)
    _, first = np.unique(nodes, return_index=True)
    uniq = nodes[np.sort(first)]  # in the record's order
    # markers (ids ≥ n_nodes, hydrostat.data.markers) are no node: their actual position is their rows'
    actual = np.where((uniq < len(x))[:, None], x[np.minimum(uniq, len(x) - 1)], np.nan)
    goal = actual.copy()
    where = {n: k for k, n in enumerate(uniq)}
    target = np.asarray(record.targets[i], dtype=float)
    measured = np.asarray(record.actual[i], dtype=float)
    for r, label in enumerate(record.target_labels):
        axis = label.rsplit(".", 1)[-1]
        if axis in _AXES:
            goal[where[nodes[r]], _AXES.index(axis)] = target[r]
            if nodes[r] >= len(x):
                actual[where[nodes[r]], _AXES.index(axis)] = measured[r]
    return goal, actual


def _check_model(model: Model, record: RunRecord) -> None:
    if list(model.exciter_names) != list(record.exciter_names):
        raise HydrostatError(
            f"the run's exciters ({len(record.exciter_names)}: {', '.join(record.exciter_names)}) are not the "
            f"model's ({len(model.exciter_names)}: {', '.join(model.exciter_names)}); build the model with the "
            "exciter set the run used")
    shape = np.shape(record.positions[0])
    if shape != model.mesh.nodes.shape:
        raise HydrostatError(f"the run's positions have shape {shape}, model {model.name} has "
                             f"{model.mesh.nodes.shape} nodes: the run belongs to another model")


def _is_right(name: str) -> bool:
    return base_group_name(name) != name and name.endswith("_R")


# -- 1. tip tracking ---------------------------------------------------------------------------
def tip_tracking_figure(record: RunRecord, spread: bool = True) -> Figure:
    """Target (dashed) and actual (solid) tip position per axis against time, and the RMS error.

    One panel per tracked axis (x, y, z for the usual ``<node>.x|y|z`` rows),
    each the mean over the target nodes of that axis' rows, in mm. With
    ``spread`` a light band shows the range over the nodes of their movement
    (each node's actual position minus its start, added to the mean start):
    it collapses onto the mean line when the tip translates rigidly and
    widens when the tip deforms — the range of the positions themselves
    would mostly show the tip's size. The bottom panel
    is the RMS over target nodes of the position error
    (:meth:`RunRecord.node_errors`), mm. Lines carry gids ``target:<axis>``,
    ``actual:<axis>`` and ``error`` so tests and scripts can find them.
    """
    _check_record(record)
    t = np.asarray(record.times, dtype=float)
    target = np.asarray(record.targets, dtype=float).reshape(len(t), -1) * MM_PER_M
    actual = np.asarray(record.actual, dtype=float).reshape(len(t), -1) * MM_PER_M
    rows = _row_axes(record.target_labels)
    n_nodes = len(np.unique(np.asarray(record.target_nodes)))
    fig = Figure(figsize=(7.5, 1.9 * len(rows) + 2.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(rows) + 1, 1, sharex=True, height_ratios=[1.0] * len(rows) + [0.8]))
    for ax, (axis, idx) in zip(axes, rows.items()):
        if spread and len(idx) > 1:
            moved = actual[:, idx] - actual[0, idx]
            start = actual[0, idx].mean()
            ax.fill_between(t, start + moved.min(axis=1), start + moved.max(axis=1), color=ACTUAL_COLOUR,
                            alpha=0.18, linewidth=0, gid=f"actual-range:{axis}")
        ax.plot(t, target[:, idx].mean(axis=1), color=TARGET_COLOUR, linestyle="--", linewidth=1.4, zorder=3,
                gid=f"target:{axis}")
        ax.plot(t, actual[:, idx].mean(axis=1), color=ACTUAL_COLOUR, linewidth=1.6, gid=f"actual:{axis}")
        name = axis if axis in _AXES else f"along {axis}"
        ax.set_ylabel(f"{name} (mm)")
        ax.grid(True, color="#ececec", linewidth=0.6)
        ax.margins(x=0)
    err = record.node_errors() * MM_PER_M
    ax = axes[-1]
    ax.plot(t, err, color=ERROR_COLOUR, linewidth=1.4, gid="error")
    ax.set_ylabel("RMS error (mm)")
    ax.set_xlabel("time (s)")
    ax.set_ylim(0, max(float(err.max()) * 1.15, 1e-3))
    ax.grid(True, color="#ececec", linewidth=0.6)
    ax.margins(x=0)
    ax.text(0.995, 0.95, f"RMS over the run {record.rms_tip_error * MM_PER_M:.2f} mm, max {err.max():.2f} mm",
            transform=ax.transAxes, ha="right", va="top", fontsize=8, color="#444444")
    handles = [Line2D([], [], color=TARGET_COLOUR, linestyle="--", linewidth=1.4, label="target"),
               Line2D([], [], color=ACTUAL_COLOUR, linewidth=1.6, label="actual")]
    if spread and any(len(i) > 1 for i in rows.values()):
        handles.append(Patch(color=ACTUAL_COLOUR, alpha=0.18, linewidth=0,
                             label="range of the nodes' movements"))
    handles.append(Line2D([], [], color=ERROR_COLOUR, linewidth=1.4, label="RMS tracking error"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=9, frameon=False)
    fig.suptitle(f"{record.task} on {record.model}: tip position, mean over {n_nodes} target "
                 f"node{'s' if n_nodes != 1 else ''}", fontsize=11)
    return fig


# -- 2. activations -----------------------------------------------------------------------------
def activations_figure(record: RunRecord, inactive_below: float = INACTIVE_BELOW) -> Figure:
    """Activation (%) of every exciter over time, coloured by muscle; idle exciters in grey.

    Colours follow :func:`hydrostat.output.plot.group_colour`, so a muscle has the
    same colour here as in the model pictures; ``_R`` exciters are dashed,
    ``_L`` and bilateral ones solid. An activation holds over its step
    [t_k, t_k+1], so each line is a step function through ``record.times``
    whose last value is repeated at the end time (ydata has K + 1 entries,
    the first K are the activations). Exciters whose peak stays at or below
    ``inactive_below`` (a fraction, default 1 %) are drawn in light grey and
    listed as inactive instead of each taking a legend entry. Lines have
    gid ``activation:<exciter>``.
    """
    _check_record(record)
    names = list(record.exciter_names)
    A = np.asarray(record.activations, dtype=float).reshape(-1, len(names))
    if not len(A):
        raise HydrostatError(f"run {record.task} on {record.model} has no steps: no activations to draw")
    t = np.asarray(record.times, dtype=float)[: len(A) + 1]
    Y = np.vstack([A, A[-1:]]) * 100.0
    peak = A.max(axis=0)
    active = peak > inactive_below
    fig = Figure(figsize=(9.0, 4.6), layout="constrained")
    ax = fig.subplots()
    handles = []
    for j, name in enumerate(names):  # idle ones first, so that the active lines are drawn over them
        if not active[j]:
            ax.plot(t, Y[:, j], drawstyle="steps-post", color=INACTIVE_COLOUR, linewidth=1.0, zorder=1,
                    linestyle="--" if _is_right(name) else "-", gid=f"activation:{name}")
    for j, name in enumerate(names):
        if active[j]:
            (line,) = ax.plot(t, Y[:, j], drawstyle="steps-post", color=group_colour(name), linewidth=1.5,
                              zorder=2, linestyle="--" if _is_right(name) else "-", gid=f"activation:{name}",
                              label=f"{name}  (peak {100 * peak[j]:.0f} %)")
            handles.append(line)
    if not active.all():
        idle = ", ".join(n for n, a in zip(names, active) if not a)
        label = textwrap.fill(f"inactive (peak ≤ {100 * inactive_below:g} %): {idle}", 30)
        handles.append(Line2D([], [], color=INACTIVE_COLOUR, linewidth=1.0, label=label))
    top = float(Y.max()) if len(Y) else 0.0
    ax.set_ylim(0, min(105.0, max(5.0, 1.1 * top)))
    ax.set_xlim(t[0], t[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("activation (%)")
    ax.grid(True, color="#ececec", linewidth=0.6)
    fig.legend(handles=handles, loc="outside right upper", fontsize=8, frameon=False,
               title="exciter (dashed: right side)", title_fontsize=8, handlelength=2.4)
    ax.set_title(f"{record.task} on {record.model}: activations of {len(names)} exciters, "
                 f"{int(active.sum())} active", fontsize=11)
    return fig


# -- 3. posture ---------------------------------------------------------------------------------
def _silhouette(P: np.ndarray, faces: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Surface edges on the outline seen along ``view``: edges between a face turned to the viewer and one not.

    Faces are outward quadrilaterals, so a face is turned to the viewer when
    its normal points against the viewing direction; edge-on faces count as
    turned away, so a box seen face-on gives its rectangle. Edges of an open
    surface (one face) are always drawn.
    """
    p = P[faces]
    n = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
    front = (n @ view) < -1e-6 * np.linalg.norm(n, axis=1)
    edges = faces[:, [0, 1, 1, 2, 2, 3, 3, 0]].reshape(-1, 2)
    key = np.sort(edges, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    n_front = np.bincount(inv, weights=np.repeat(front, 4).astype(float), minlength=len(uniq))
    n_all = np.bincount(inv, minlength=len(uniq))
    return uniq[((n_all == 2) & (n_front == 1)) | (n_all == 1)]


def _chains(edges: np.ndarray) -> list[list[int]]:
    """Join edges into polylines (split at junctions), so that a dashed outline dashes evenly along it."""
    adj: dict[int, list[tuple[int, int]]] = {}
    for k, (a, b) in enumerate(edges.tolist()):
        adj.setdefault(a, []).append((b, k))
        adj.setdefault(b, []).append((a, k))
    used = np.zeros(len(edges), dtype=bool)
    chains = []
    for start in [n for n, e in adj.items() if len(e) != 2] + list(adj):
        while True:
            nxt = next(((b, k) for b, k in adj[start] if not used[k]), None)
            if nxt is None:
                break
            chain, cur = [start], start
            while nxt is not None:
                b, k = nxt
                used[k] = True
                chain.append(b)
                cur = b
                if len(adj[cur]) != 2:
                    break
                nxt = next(((c, j) for c, j in adj[cur] if not used[j]), None)
            chains.append(chain)
    return chains


class View(NamedTuple):
    """How a posture panel looks at the body: a projection onto two coordinate axes."""

    title: str
    horizontal: int
    """The coordinate (0 x, 1 y, 2 z) along the panel's horizontal axis."""
    vertical: int
    """The coordinate along its vertical axis."""
    direction: np.ndarray
    """The viewing direction (3,), from the viewer into the page: faces far along it are painted first."""
    reversed: bool
    """The horizontal axis runs from large to small values (as a viewer on that side sees it)."""


def _views(model: Model, record: RunRecord) -> list[View]:
    """The two panels' views.

    Lateral: the x–z plane seen along +y (as :mod:`hydrostat.output.plot`'s
    mid-sagittal panel). Frontal: the y–z plane seen facing the tip, along
    +x for the tongue (tip at small x) and along −x for the beam (tip at
    large x); the horizontal axis runs as a viewer facing the tip sees it,
    reversed when looking along +x (as :mod:`hydrostat.output.plot`'s front panel).
    """
    X = model.mesh.nodes
    nodes = np.asarray(record.target_nodes, dtype=np.int64)
    body = X[model.mesh.nodes_in_elements()]
    nodes = nodes[nodes < len(X)]  # markers are not nodes
    tip_low = len(nodes) == 0 or X[nodes, 0].mean() <= body[:, 0].mean()
    sign = 1.0 if tip_low else -1.0
    front = View(f"front (facing the tip, looking along {'+' if tip_low else '−'}x)", 1, 2,
                 np.array([sign, 0.0, 0.0]), tip_low)
    return [lateral_view(), front]


def lateral_view(title: str = "lateral (x–z, looking along +y)") -> View:
    """The lateral panel's view for :class:`PostureView`: the x–z plane seen along +y, titled ``title``."""
    return View(title, 0, 2, np.array([0.0, 1.0, 0.0]), False)


class PostureView:
    """One panel of a posture: surface painted far to near, outlines, fibres, tip markers; redrawable per frame.

    ``view``: a :class:`View`, e.g. :func:`lateral_view`; ``rest`` (N, 3) the outline drawn dashed, in mm (:data:`MM_PER_M`); ``seg_nodes`` (S, 2)
    the fibre segments' end nodes, coloured by ``cmap`` under ``norm``; ``faces`` the surface quads
    (``Mesh.surface_faces``). :meth:`update` draws a state."""

    def __init__(self, ax, view, rest: np.ndarray, seg_nodes: np.ndarray, faces: np.ndarray, norm: Normalize,
                 cmap: str, rest_label: str):
        self.ax, self.faces, self.seg_nodes = ax, faces, seg_nodes
        view = View(*view)
        title, self.h, self.v, self.dir, self.flip = view
        hv = [self.h, self.v]
        rest_lines = [rest[c][:, hv] for c in _chains(_silhouette(rest, faces, self.dir))]
        self.surface = PolyCollection([], facecolors=MESH_FACE, edgecolors=MESH_EDGE, linewidths=0.3, zorder=1,
                                      gid="surface")
        ax.add_collection(self.surface)
        self.outline = LineCollection([], zorder=2, gid="outline", **OUTLINE_STYLE)
        ax.add_collection(self.outline)
        self.rest = LineCollection(rest_lines, zorder=3, gid="rest", label=rest_label, **REST_STYLE)
        ax.add_collection(self.rest)
        self.fibres = LineCollection(np.zeros((len(seg_nodes), 2, 2)), cmap=cmap, norm=norm, linewidths=1.1,
                                     zorder=4, gid="fibres")
        ax.add_collection(self.fibres)
        (self.goal,) = ax.plot([], [], zorder=6, gid="target positions", **GOAL_STYLE)
        (self.actual,) = ax.plot([], [], zorder=5, gid="actual positions", **ACTUAL_STYLE)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(f"{_AXES[self.h]} (mm)" + (", axis reversed" if self.flip else ""))
        ax.set_ylabel(f"{_AXES[self.v]} (mm)")
        ax.tick_params(labelsize=8)
        ax.grid(True, color="#f2f2f2", linewidth=0.5, zorder=0)
        ax.set_axisbelow(True)

    def limits(self, lo: np.ndarray, hi: np.ndarray) -> None:
        h, v = self.h, self.v
        self.ax.set_xlim((hi[h], lo[h]) if self.flip else (lo[h], hi[h]))
        self.ax.set_ylim(lo[v], hi[v])

    def update(self, P: np.ndarray, a_seg: np.ndarray, goal: np.ndarray, actual: np.ndarray) -> None:
        """Draw positions ``P`` (mm, all nodes), segment activations, target and actual tip positions (mm)."""
        hv = [self.h, self.v]
        order = np.argsort(-(P[self.faces] @ self.dir).mean(axis=1))  # painter's algorithm: far faces first
        self.surface.set_verts(P[self.faces[order]][:, :, hv])
        self.outline.set_segments([P[c][:, hv] for c in _chains(_silhouette(P, self.faces, self.dir))])
        self.fibres.set_segments(P[self.seg_nodes][:, :, hv])
        self.fibres.set_array(np.asarray(a_seg, dtype=float))
        # thicker when active, so active fibres stand out where idle ones cross them
        self.fibres.set_linewidths(0.6 + 1.8 * np.clip(a_seg, 0.0, 1.0))
        self.goal.set_data(goal[:, self.h], goal[:, self.v])
        self.actual.set_data(actual[:, self.h], actual[:, self.v])


class _Posture:
    """Both panels of a posture figure, the colour bar and the legend; shared by the still and the animation."""

    def __init__(self, model: Model, record: RunRecord, states: Sequence[int], cmap: str, figwidth: float):
        _check_record(record)
        _check_model(model, record)
        self.model, self.record = model, record
        seg = model.muscles.segments(model.mesh)
        self.E = model.muscles.excitation_matrix(seg)
        faces, _ = model.mesh.surface_faces()
        rest = np.asarray(record.positions[0], dtype=float)
        at_rest = np.allclose(rest, model.mesh.nodes, rtol=0, atol=1e-12)
        rest_label = "rest" if at_rest else f"start (t = {record.times[0]:g} s)"
        views = _views(model, record)

        shown = model.mesh.nodes_in_elements()
        shown[seg.nodes.ravel()] = True
        pts = [rest[shown]]
        for i in states:
            x = np.asarray(record.positions[i], dtype=float)
            pts += [x[shown], _markers(record, x, i)[0]]
        pts = np.vstack(pts) * MM_PER_M
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = 0.05 * (hi - lo).max()
        lo, hi = lo - pad, hi + pad

        widths = [hi[v[1]] - lo[v[1]] for v in views]
        height = hi[2] - lo[2]
        fig_h = min(9.0, max(3.2, (figwidth - 2.2) * height / sum(widths) + 1.9))
        self.fig = Figure(figsize=(figwidth, fig_h), layout="constrained")
        axes = self.fig.subplots(1, 2, width_ratios=widths)
        norm = Normalize(0.0, 1.0)
        self.views = [PostureView(ax, v, rest * MM_PER_M, seg.nodes, faces, norm, cmap, rest_label)
                      for ax, v in zip(axes, views)]
        for pv in self.views:
            pv.limits(lo, hi)
        cb = self.fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=list(axes), shrink=0.85, pad=0.02)
        cb.set_label("fibre activation (0–1)")
        handles = [Line2D([], [], color=REST_STYLE["colors"], linewidth=0.9, linestyle=(0, (4, 2.5)),
                          label=f"{rest_label} outline"),
                   Patch(facecolor=MESH_FACE, edgecolor=OUTLINE_STYLE["colors"], linewidth=0.8,
                         label="current surface"),
                   Line2D([], [], label="target position", **GOAL_STYLE),
                   Line2D([], [], label="actual position (target node)", **ACTUAL_STYLE)]
        self.fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8.5, frameon=False)
        self.title = self.fig.suptitle("", fontsize=11)

    def segment_activation(self, i: int) -> np.ndarray:
        return np.asarray(self.E @ _activation_at(self.record, i), dtype=float)

    def show(self, i: int) -> None:
        r = self.record
        x = np.asarray(r.positions[i], dtype=float)
        goal, actual = _markers(r, x, i)
        a_seg = self.segment_activation(i)
        for pv in self.views:
            pv.update(x * MM_PER_M, a_seg, goal * MM_PER_M, actual * MM_PER_M)
        err = r.node_errors()[i] * MM_PER_M
        self.title.set_text(f"{r.task} on {r.model}: t = {r.times[i]:.3f} s (state {i} of {len(r.times) - 1}), "
                            f"RMS tip error {err:.2f} mm")


def posture_figure(model: Model, record: RunRecord, step: int = -1, cmap: str = FIBRE_CMAP) -> Figure:
    """Lateral (x–z) and frontal (y–z) views of the posture at state ``step`` (default: the last), in mm.

    The current surface is painted far to near in light grey with its
    outline; the rest outline is dashed, so the deformation reads at a
    glance. Every fibre segment is one line of a
    :class:`~matplotlib.collections.LineCollection` (gid ``fibres``) whose
    array is the segment activation a_seg = E a, E the model's excitation
    matrix and a the activations of the step that ended at this state (zero
    at the first state), coloured by ``cmap`` over 0–1 (colour bar). Target
    positions of the tip nodes are crosses, their actual positions dots.
    The record's exciters must be the model's.
    """
    i = _step_index(record, step)
    p = _Posture(model, record, [i], cmap, figwidth=11.0)
    p.show(i)
    return p.fig


# -- 4. animation ---------------------------------------------------------------------------------
def animate(model: Model, record: RunRecord, path: str | Path, fps: int = 20, every: int = 1,
            progress: bool = True, dpi: int = 80, cmap: str = FIBRE_CMAP) -> Path:
    """Write the movement as a GIF (Pillow) or, for a ``.mp4`` path, an MP4 (needs ffmpeg); returns ``path``.

    Frames are the panels of :func:`posture_figure` at states 0, ``every``,
    2·``every``, … and always the last state, with fixed axis limits that
    hold the whole movement. ``fps`` is frames per second of the file: with
    h = 10 ms and every = 1, fps = 20 plays the movement 5× slowed. The file
    is written under a temporary name in the same directory and renamed,
    so a reader never sees a half-written animation. ``progress``: a tqdm
    bar when there are more than 20 frames.
    """
    from matplotlib.animation import FFMpegWriter, PillowWriter

    path = Path(path)
    if every < 1:
        raise HydrostatError(f"every must be ≥ 1, got {every}")
    if fps <= 0:
        raise HydrostatError(f"fps must be positive, got {fps}")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        writer = PillowWriter(fps=fps)
    elif suffix == ".mp4":
        if not FFMpegWriter.isAvailable():
            raise HydrostatError(f"cannot write {path}: MP4 needs ffmpeg, which is not installed; "
                                 "write a .gif instead")
        writer = FFMpegWriter(fps=fps, codec="h264", extra_args=["-pix_fmt", "yuv420p"])
    else:
        raise HydrostatError(f"cannot write an animation as {path.name}: use a .gif or .mp4 file name")
    _check_record(record)
    frames = list(range(0, len(record.times), every))
    if frames[-1] != len(record.times) - 1:
        frames.append(len(record.times) - 1)
    posture = _Posture(model, record, frames, cmap, figwidth=9.0)
    posture.fig.set_dpi(dpi)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    it: Iterable[int] = frames
    bar = None
    if progress and len(frames) > 20:
        from tqdm import tqdm

        it = bar = tqdm(frames, desc=f"animation {path.name}", unit="frame")
    try:
        with writer.saving(posture.fig, tmp, dpi):
            # lay the figure out once: the limits hold every frame, so only the artists' data change
            posture.show(frames[-1])
            posture.fig.draw_without_rendering()
            with rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
                posture.fig.set_layout_engine(None)  # no engine: grab_frame draws without laying out again
            for i in it:
                posture.show(i)
                writer.grab_frame()
        publish(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    return path


# -- 5. peak activation table -------------------------------------------------------------------------
def _peaks_of(item: Any) -> tuple[str, Mapping[str, float]]:
    """(task, {exciter: peak}) from a RunRecord, a run summary dict or a (task, peaks) pair."""
    if hasattr(item, "peak_activation") and callable(item.peak_activation):
        return str(item.task), item.peak_activation()
    if isinstance(item, Mapping) and "peak_activation" in item:
        return str(item.get("task", "?")), item["peak_activation"]
    if isinstance(item, Sequence) and not isinstance(item, str) and len(item) == 2 \
            and isinstance(item[1], Mapping):
        return str(item[0]), item[1]
    raise HydrostatError(f"cannot read peak activations from a {type(item).__name__}: give a RunRecord, "
                         "a run summary (with 'task' and 'peak_activation') or a (task, {exciter: peak}) pair")


def _table_rows(task: str, peaks: Mapping[str, float], order: Sequence[str]) -> list[tuple[str, dict[str, float]]]:
    """One row for bilateral exciters (GGP …), two — left then right — for unilateral ones (GGP_L, GGP_R …).

    An unsided exciter in a unilateral set drives both sides, so it enters
    both rows.
    """
    unknown = [n for n in peaks if base_group_name(n) not in order]
    if unknown:
        raise HydrostatError(
            f"{task}: exciter{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
            f"{'are' if len(unknown) > 1 else 'is'} not one of the muscles {', '.join(order)} "
            "(bilateral NAME or unilateral NAME_L / NAME_R); pass exciter_order with the base names of this model")
    values: dict[str, dict[str, float]] = {"": {}, "L": {}, "R": {}}
    for name, v in peaks.items():
        v = float(v)
        if not np.isfinite(v) or v < -1e-9 or v > 1 + 1e-9:
            raise HydrostatError(f"{task}: peak activation of {name} is {v}; peaks are fractions in [0, 1]")
        base = base_group_name(name)
        values[name[-1] if base != name else ""][base] = v
    both = values[""]
    if not values["L"] and not values["R"]:
        return [(task, both)]
    clash = sorted(set(both) & (set(values["L"]) | set(values["R"])))
    if clash:
        raise HydrostatError(f"{task}: {', '.join(clash)} appear both bilateral and split into _L/_R")
    return [(f"{task} (left)", both | values["L"]), (f"{task} (right)", both | values["R"])]


def peak_activation_table(records: Sequence[Any], exciter_order: Sequence[str] = MUSCLE_ORDER,
                          decimals: int = 0, model: str | None = None) -> tuple[str, Figure]:
    """The paper's Fig. 2: peak activation (%) per task (rows) and muscle (columns); markdown and a heat map.

    ``records``: RunRecords, run summaries (``RunRecord.summary()`` dicts) or
    (task, {exciter: peak}) pairs with peaks as fractions in [0, 1]. A
    bilateral record (exciters GGP, GGM …) gives one row ``<task>``, a
    unilateral one (GGP_L, GGP_R …) two rows, ``<task> (left)`` from the
    ``_L`` exciters and ``<task> (right)`` from the ``_R`` ones. Columns are
    ``exciter_order`` (base names; the beam's would be UL, LL, TRANS, VERT);
    a muscle a record lacks shows as "–". Values are printed with
    ``decimals`` decimals. An exciter whose base name is not a column is an
    error, so that no activation silently drops out of the table. ``model``: named in the heat map's title
    (two models' maps look alike).
    """
    order = list(exciter_order)
    if not records:
        raise HydrostatError("no runs given: the table needs at least one")
    rows: list[tuple[str, dict[str, float]]] = []
    for item in records:
        task, peaks = _peaks_of(item)
        rows += _table_rows(task, peaks, order)
    M = np.array([[r.get(c, np.nan) for c in order] for _, r in rows], dtype=float) * 100.0

    def cell(v: float) -> str:
        return "–" if np.isnan(v) else f"{v:.{decimals}f}"

    lines = ["| task | " + " | ".join(order) + " |", "|---|" + "---:|" * len(order)]
    lines += [f"| {name} | " + " | ".join(cell(v) for v in M[k]) + " |" for k, (name, _) in enumerate(rows)]
    text = "\n".join(lines) + "\n"

    label_w = max(len(name) for name, _ in rows)
    fig = Figure(figsize=(1.6 + 0.07 * label_w + 0.62 * len(order), 1.5 + 0.42 * len(rows)), layout="constrained")
    ax = fig.subplots()
    cmap = colormaps["YlOrRd"].with_extremes(bad="#f0f0f0")  # a muscle the run lacks: a pale cell
    im = ax.imshow(np.ma.masked_invalid(M), cmap=cmap, vmin=0.0, vmax=100.0, aspect="auto")
    for k in range(M.shape[0]):
        for j in range(M.shape[1]):
            v = M[k, j]
            ax.text(j, k, cell(v), ha="center", va="center", fontsize=8.5,
                    color="white" if (not np.isnan(v) and v > 60) else "black")
    ax.set_xticks(range(len(order)), order, fontsize=9)
    ax.set_yticks(range(len(rows)), [name for name, _ in rows], fontsize=9)
    ax.xaxis.tick_top()
    ax.tick_params(length=0)
    ax.set_xticks(np.arange(-0.5, len(order)), minor=True)
    ax.set_yticks(np.arange(-0.5, len(rows)), minor=True)
    ax.grid(which="minor", color="white", linewidth=1.5)
    ax.tick_params(which="minor", length=0)
    for s in ax.spines.values():
        s.set_visible(False)
    cb = fig.colorbar(im, ax=ax, shrink=0.9, pad=0.02)
    cb.set_label("peak activation (%)")
    fig.suptitle("peak activation per task and muscle (%)" + (f": {model}" if model else ""), fontsize=11)
    return text, fig


# -- 6. all figures of a run ------------------------------------------------------------------------------
def save_run_figures(model: Model, record: RunRecord, out_dir: str | Path, animation: bool = True,
                     dpi: int = 100, progress: bool = True, animation_every: int = 1,
                     animation_dpi: int = 80) -> dict[str, Path]:
    """Write a run's figures into ``out_dir``, each atomically; returns {name: path}.

    ``tip_tracking.png``, ``activations.png``, ``posture.png`` (the state
    whose targets are farthest from rest: the deformed posture of a
    rest → deformed → rest task), ``posture_final.png`` (the last state) and,
    with ``animation``, ``movement.gif``. A run without steps has no
    activations figure and no animation (nothing moved).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"tip_tracking": save_figure(tip_tracking_figure(record), out / "tip_tracking.png", dpi)}
    if record.n_steps:
        paths["activations"] = save_figure(activations_figure(record), out / "activations.png", dpi)
    p = np.asarray(record.targets)
    peak = int(np.argmax(np.abs(p - p[0]).sum(axis=1))) if len(p) else -1
    paths["posture"] = save_figure(posture_figure(model, record, step=peak), out / "posture.png", dpi)
    paths["posture_final"] = save_figure(posture_figure(model, record), out / "posture_final.png", dpi)
    if animation and record.n_steps:
        paths["movement"] = animate(model, record, out / "movement.gif", progress=progress,
                                    every=animation_every, fps=max(1, round(20 / animation_every)),
                                    dpi=animation_dpi)
    return paths
