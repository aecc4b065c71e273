"""Fig. 1-like model pictures (hydrostat/plot.py): panels, fibres, colours, files."""
from __future__ import annotations

import pytest
from matplotlib.collections import LineCollection
from matplotlib.colors import to_hex

from hydrostat.output.plot import GROUP_COLOURS, group_colour, model_figure, save_model_figure
from problems.artisynth import load_artisynth
from problems.beam import beam


def _fibres(ax) -> dict[str, LineCollection]:
    return {c.get_gid().split(":", 1)[1]: c for c in ax.collections
            if isinstance(c, LineCollection) and (c.get_gid() or "").startswith("fibres:")}


def _check_figure(model, fig):
    axes = fig.axes
    assert len(axes) == 3
    seg = model.muscles.segments(model.mesh)
    for ax in axes:
        fib = _fibres(ax)
        assert set(fib) == {g.name for g in model.muscles.groups}
        assert sum(len(c.get_segments()) for c in fib.values()) == len(seg)
        for g in model.muscles.groups:
            assert len(fib[g.name].get_segments()) == g.n_segments
        assert ax.get_aspect() == 1.0
        assert "(mm)" in ax.get_xlabel() and "(mm)" in ax.get_ylabel()
        gids = {a.get_gid() for a in ax.lines}
        assert {"fixed", "targets"} <= gids
        fixed = next(a for a in ax.lines if a.get_gid() == "fixed")
        assert len(fixed.get_xdata()) == len(model.fixed_nodes)
    return axes


def test_beam_figure_panels_and_fibres():
    m = beam()
    axes = _check_figure(m, model_figure(m))
    front, back, side = axes
    assert front.get_xlim()[0] > front.get_xlim()[1]  # front view: +y on the left, −y on the right
    assert back.get_xlim()[0] < back.get_xlim()[1]
    assert side.get_xlabel().startswith("x") and side.get_ylabel().startswith("z")
    lo, hi = side.get_xlim()
    assert lo < 0 < 60 < hi  # the whole 60 mm beam, in mm


def test_colours_by_base_group():
    m = beam()
    fib = _fibres(model_figure(m).axes[0])
    col = {name: to_hex(c.get_colors()[0]) for name, c in fib.items()}
    assert col["UL_L"] == col["UL_R"] and col["VERT_L"] == col["VERT_R"]  # sides share a colour
    assert len({col["UL_L"], col["LL_L"], col["TRANS"], col["VERT_L"]}) == 4  # muscles differ
    assert group_colour("GGP_L") == group_colour("GGP_R") == GROUP_COLOURS["GGP"]
    assert group_colour("NEW_L") == group_colour("NEW_R") and group_colour("NEW") == group_colour("NEW_L")
    assert len(set(GROUP_COLOURS[k] for k in ("GGP", "GGM", "GGA", "STY", "GH", "MH", "HG",
                                              "VERT", "TRANS", "IL", "SL"))) == 11


def test_legend_one_entry_per_muscle():
    m = beam()
    fig = model_figure(m)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[:4] == ["UL", "LL", "TRANS", "VERT"]
    assert any(lbl.startswith("fixed nodes") for lbl in labels)
    assert any(lbl.startswith("target nodes") for lbl in labels)


def test_deformed_positions_and_goals():
    m = beam()
    x = m.mesh.nodes.copy()
    x[:, 2] += 0.01 * (x[:, 0] / 0.06) ** 2
    goal = m.mesh.nodes[m.node_sets["tip"]] + [0, 0, 0.015]
    fig = model_figure(m, x, targets=goal)
    side = fig.axes[2]
    assert side.get_ylim()[1] > 25.0  # goals 15 mm above the 10 mm top face are in view
    assert any(a.get_gid() == "goal" for a in side.lines)


def test_save_png(tmp_path):
    path = save_model_figure(beam(divisions=(6, 2, 2)), tmp_path / "sub" / "beam.png", dpi=60)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.mark.artisynth
def test_artisynth_figure(data_dir):
    m = load_artisynth(data_dir)
    _check_figure(m, model_figure(m))
    fib = _fibres(model_figure(m).axes[2])
    assert to_hex(fib["GGP_L"].get_colors()[0]) == to_hex(fib["GGP_R"].get_colors()[0])
    assert to_hex(fib["GGP_L"].get_colors()[0]) != to_hex(fib["STY_L"].get_colors()[0])
    assert sum(len(c.get_segments()) for c in fib.values()) == 1574
