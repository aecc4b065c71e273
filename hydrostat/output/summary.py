"""What a model contains, in numbers: for reports, the CLI and sanity checks.

:func:`model_summary` counts without building a discretisation (no kernels
compiled): DOF and constraints come from the model's own definitions, which
:class:`~hydrostat.fe.assembly.Discretisation` uses as well.
"""
from __future__ import annotations

import re
from typing import Any

import numpy as np

from ..fe.model import Model

_SIDE = re.compile(r"(.+)_([LR])", re.ASCII)


def base_group_name(name: str) -> str:
    """``GGP_L`` → ``GGP``: the muscle a left/right group belongs to; an unpaired name stays as it is.

    Bilateral pairs share an exciter in the bilateral set and a colour in
    pictures, so reports group them by this name.
    """
    m = _SIDE.fullmatch(name)
    return m.group(1) if m else name


def model_summary(model: Model) -> dict[str, Any]:
    """Counts of ``model`` as plain Python values (JSON-ready).

    Keys: ``model``, ``nodes``, ``elements``, ``dof``, ``constraints``,
    ``fixed_nodes``, ``fascicles``, ``segments``, ``max_force`` (sum of the
    group forces, N), ``volume`` (rest, m³), ``node_sets`` (name → size),
    ``exciters`` (names), ``dropped_nodes`` (mesh nodes in no element that a
    model file's ``drop_orphan_nodes = true`` removed; 0 otherwise) and
    ``groups``: one dict per group with ``name``,
    ``base``, ``fascicles``, ``segments``, ``max_force`` (the group's F_max,
    N) and ``elements`` (its element count, or None when it has none).
    """
    groups = []
    for g in model.muscles.groups:
        groups.append({
            "name": g.name,
            "base": base_group_name(g.name),
            "fascicles": len(g.fascicles),
            "segments": g.n_segments,
            "max_force": float(g.max_force),
            "elements": None if g.elements is None else int(len(g.elements)),
        })
    return {
        "model": model.name,
        "nodes": int(model.mesh.n_nodes),
        "elements": int(model.mesh.n_elements),
        "dof": int(model.n_dof),
        "constraints": int(model.n_constraints),
        "fixed_nodes": int(len(model.fixed_nodes)),
        "fascicles": sum(g["fascicles"] for g in groups),
        "segments": sum(g["segments"] for g in groups),
        "max_force": float(sum(g["max_force"] for g in groups)),
        "volume": float(np.sum(model.mesh.element_volumes())),
        "node_sets": {k: int(len(v)) for k, v in model.node_sets.items()},
        "exciters": list(model.exciter_names),
        "dropped_nodes": int((model.source or {}).get("dropped_nodes", 0)),
        "groups": groups,
    }


def summary_markdown(model: Model | dict[str, Any]) -> str:
    """The summary as markdown: a table of model counts, then one row per muscle group."""
    s = model if isinstance(model, dict) else model_summary(model)
    lines = [
        f"# Model `{s['model']}`",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| nodes | {s['nodes']} |",
        f"| hexahedra | {s['elements']} |",
        f"| degrees of freedom | {s['dof']} |",
        f"| volume constraints | {s['constraints']} |",
        f"| fixed nodes | {s['fixed_nodes']} |",
        f"| rest volume | {s['volume'] * 1e6:.2f} cm³ |",
        f"| muscle groups | {len(s['groups'])} |",
        f"| fascicles | {s['fascicles']} |",
        f"| fibre segments | {s['segments']} |",
    ]
    if s.get("dropped_nodes"):
        lines.append(f"| orphan nodes dropped (in no element) | {s['dropped_nodes']} |")
    for name, n in s["node_sets"].items():
        lines.append(f"| node set `{name}` | {n} |")
    lines += [
        "",
        f"Exciters ({len(s['exciters'])}): {', '.join(s['exciters']) or 'none'}",
        "",
        "| group | fascicles | segments | elements | F_max (N) |",
        "|---|---:|---:|---:|---:|",
    ]
    for g in s["groups"]:
        el = "–" if g["elements"] is None else str(g["elements"])
        lines.append(f"| {g['name']} | {g['fascicles']} | {g['segments']} | {el} | {g['max_force']:.2f} |")
    lines.append(f"| **total** | **{s['fascicles']}** | **{s['segments']}** | | **{s['max_force']:.2f}** |")
    return "\n".join(lines) + "\n"
