"""Pictures of a model in the manner of the paper's Fig. 1: three orthographic views.

Panels: *front* (looking along +x: the y–z plane, with −y to the right as
a viewer facing the tongue sees it), *back* (looking along −x) and
*mid-sagittal* (the x–z plane, looking along +y). Each shows the outer
surface of the mesh, painted far-to-near in light grey so that only the
faces a viewer sees show their edges; every fibre segment on top of it,
coloured by muscle (one fixed colour per base group name, so GGP_L and GGP_R
match and a colour means the same muscle in every picture, the beam's
included); fixed nodes as black dots and target (``tip``) nodes as yellow
diamonds. Axes are equal in mm.

Only :class:`matplotlib.figure.Figure` is used, never pyplot, so that
drawing works without a display or a GUI backend (and in threads).
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..fe.model import Model
from .summary import base_group_name

#: colour of each muscle (base group name). Genioglossus parts in blues (dark
#: posterior to light anterior), the other extrinsics in warm colours; the beam's upper
#: and lower longitudinal fibres take the colours of the tongue's superior and
#: inferior longitudinal muscles, which they stand for.
GROUP_COLOURS: dict[str, str] = {
    "GGP": "#08306b",
    "GGM": "#1f77b4",
    "GGA": "#6baed6",
    "STY": "#d62728",
    "GH": "#8c564b",
    "MH": "#e377c2",
    "HG": "#ff7f0e",
    "VERT": "#2ca02c",
    "TRANS": "#9467bd",
    "IL": "#a6a600",
    "SL": "#009e8f",
    "UL": "#009e8f",
    "LL": "#a6a600",
}

#: colours for other names, chosen by a stable hash of the name
_FALLBACK = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#31a354", "#756bb1",
             "#e6550d", "#636363", "#969696", "#9c9ede", "#cedb9c", "#e7cb94", "#e7969c", "#de9ed6")

MESH_FACE = "#eeeeee"
MESH_EDGE = "#b8b8b8"
FIXED_STYLE = dict(marker="o", color="black", markersize=2.5, linestyle="none")
TARGET_STYLE = dict(marker="D", markerfacecolor="#ffd400", markeredgecolor="black", markeredgewidth=0.6,
                    markersize=4.5, linestyle="none")
GOAL_STYLE = dict(marker="+", color="#d40000", markersize=7, markeredgewidth=1.2, linestyle="none")

#: (title, horizontal axis, vertical axis, viewing direction, flip horizontal)
VIEWS = (
    ("front (looking along +x)", 1, 2, np.array([1.0, 0.0, 0.0]), True),
    ("back (looking along −x)", 1, 2, np.array([-1.0, 0.0, 0.0]), False),
    ("mid-sagittal (x–z, looking along +y)", 0, 2, np.array([0.0, 1.0, 0.0]), False),
)
_AXIS = "xyz"


def group_colour(name: str) -> str:
    """Colour of muscle group ``name``: its base name's entry in :data:`GROUP_COLOURS`, else a stable pick."""
    base = base_group_name(name)
    if base in GROUP_COLOURS:
        return GROUP_COLOURS[base]
    return _FALLBACK[zlib.crc32(base.encode()) % len(_FALLBACK)]


def model_figure(model: Model, x: np.ndarray | None = None, targets: np.ndarray | None = None,
                 title: str | None = None) -> Figure:
    """Front, back and mid-sagittal views of ``model`` at positions ``x`` (default: rest).

    ``targets`` (k, 3), optional: goal positions to mark with red crosses
    (e.g. a task's deformed keyframe). Each fibre group is one
    :class:`~matplotlib.collections.LineCollection` per panel, with gid
    ``"fibres:<group>"`` and one line per segment.
    """
    X = model.mesh.nodes if x is None else np.asarray(x, dtype=float)
    P = X * 1e3  # mm
    faces, _ = model.mesh.surface_faces()
    seg = model.muscles.segments(model.mesh)
    groups = model.muscles.groups
    tip = np.asarray(model.node_sets.get("tip", []), dtype=np.int64)
    goal = None if targets is None else np.asarray(targets, dtype=float).reshape(-1, 3) * 1e3

    shown = model.mesh.nodes_in_elements()
    shown[seg.nodes.ravel()] = True
    shown[model.fixed_nodes] = True
    pts = P[shown] if goal is None else np.vstack([P[shown], goal])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.04 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad

    widths = [hi[1] - lo[1], hi[1] - lo[1], hi[0] - lo[0]]
    height = hi[2] - lo[2]
    # panels of equal height side by side; the figure as tall as they need
    # plus room for titles, tick labels and the legend (inches)
    fig_w = min(18.0, max(9.0, 4.2 * sum(widths) / height))
    fig_h = (fig_w - 1.6) * height / sum(widths) + 2.0
    fig = Figure(figsize=(fig_w, fig_h), layout="constrained")
    axes = fig.subplots(1, 3, width_ratios=widths)
    for ax, (name, h, v, view, flip) in zip(axes, VIEWS):
        # painter's algorithm: the surface far to near, so nearer faces hide farther edges
        depth = (P[faces] @ view).mean(axis=1)
        order = np.argsort(-depth)
        polys = P[faces[order]][:, :, [h, v]]
        ax.add_collection(PolyCollection(polys, facecolors=MESH_FACE, edgecolors=MESH_EDGE,
                                         linewidths=0.35, zorder=1, gid="mesh"))
        for gi, g in enumerate(groups):
            sel = seg.group == gi
            lines = P[seg.nodes[sel]][:, :, [h, v]]
            ax.add_collection(LineCollection(lines, colors=group_colour(g.name), linewidths=0.9,
                                             zorder=2, gid=f"fibres:{g.name}"))
        if len(model.fixed_nodes):
            ax.plot(P[model.fixed_nodes, h], P[model.fixed_nodes, v], zorder=5, gid="fixed", **FIXED_STYLE)
        if len(tip):
            ax.plot(P[tip, h], P[tip, v], zorder=4, gid="targets", **TARGET_STYLE)
        if goal is not None:
            ax.plot(goal[:, h], goal[:, v], zorder=6, gid="goal", **GOAL_STYLE)
        ax.set_xlim((hi[h], lo[h]) if flip else (lo[h], hi[h]))
        ax.set_ylim(lo[v], hi[v])
        ax.set_aspect("equal")
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(f"{_AXIS[h]} (mm)" + (", axis reversed" if flip else ""))
        ax.set_ylabel(f"{_AXIS[v]} (mm)")
        ax.tick_params(labelsize=8)
        ax.grid(True, color="#f4f4f4", linewidth=0.5, zorder=0)
        ax.set_axisbelow(True)

    handles = []
    for base in dict.fromkeys(base_group_name(g.name) for g in groups):
        handles.append(Line2D([], [], color=group_colour(base), linewidth=2.2, label=base))
    if len(model.fixed_nodes):
        handles.append(Line2D([], [], label=f"fixed nodes ({len(model.fixed_nodes)})", **FIXED_STYLE))
    if len(tip):
        handles.append(Line2D([], [], label=f"target nodes ({len(tip)})", **TARGET_STYLE))
    if goal is not None:
        handles.append(Line2D([], [], label="goal positions", **GOAL_STYLE))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8), fontsize=9,
               frameon=False, handlelength=1.6, columnspacing=1.4)
    n_fasc = sum(len(g.fascicles) for g in groups)
    fig.suptitle(title or (f"{model.name}: {model.mesh.n_elements} hexahedra, {model.mesh.n_nodes} nodes, "
                           f"{n_fasc} fascicles, {len(seg)} fibre segments"), fontsize=11)
    return fig


def save_model_figure(model: Model, path: str | Path, x: np.ndarray | None = None,
                      targets: np.ndarray | None = None, dpi: int = 100) -> Path:
    """Render :func:`model_figure` to ``path`` (format from its suffix, e.g. .png), atomically."""
    from .io import save_figure

    return save_figure(model_figure(model, x, targets), path, dpi=dpi)
