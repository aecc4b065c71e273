"""Figures of a tracking run (hydrostat/figures.py): each picture carries exactly the record's numbers."""
from __future__ import annotations

import copy
import warnings

import numpy as np
import pytest
from matplotlib.collections import LineCollection
from matplotlib.colors import to_hex
from PIL import Image

from hydrostat.errors import HydrostatError
from hydrostat.output.figures import (INACTIVE_COLOUR, MUSCLE_ORDER, View, activations_figure, animate, lateral_view,
                               peak_activation_table, posture_figure, save_run_figures, tip_tracking_figure)
from hydrostat.fe.muscles import Exciter
from hydrostat.output.plot import group_colour
from hydrostat.output.run import track
from hydrostat.fe.step import Simulator
from problems.beam import beam
from problems.tasks import get_task

STEPS = 10


@pytest.fixture(scope="module")
def model():
    return beam(divisions=(6, 2, 2), longitudinal_force=2.0, transverse_force=2.0, vertical_force=2.0)


@pytest.fixture(scope="module")
def tracked(model):
    """Ten controlled steps of upward bending with all nine tip-face nodes as targets (27 rows)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the qpOASES banner and a possible tracking warning are not under test
        return track(Simulator(model), get_task("upward-bending", model), steps=STEPS, progress=False,
                     frames=False, warn_ratio=10.0)


@pytest.fixture
def record(tracked):
    """The tracked run with known activations: random ones, VERT_R never active, UL_L at 0.5 % (idle)."""
    rec = copy.deepcopy(tracked)
    rng = np.random.default_rng(3)
    A = rng.uniform(0.05, 0.95, size=(STEPS, len(rec.exciter_names)))
    A[:, rec.exciter_names.index("VERT_R")] = 0.0
    A[:, rec.exciter_names.index("UL_L")] = 0.005
    rec.activations = list(A)
    return rec


def _lines(ax, prefix):
    return {ln.get_gid().split(":", 1)[1]: ln for ln in ax.lines if (ln.get_gid() or "").startswith(prefix)}


def _gid(ax, gid):
    return [a for a in [*ax.lines, *ax.collections] if a.get_gid() == gid]


# -- tip tracking ---------------------------------------------------------------------------
def test_tip_tracking_lines_are_the_mean_over_nodes_in_mm(tracked):
    rec = copy.deepcopy(tracked)
    rng = np.random.default_rng(5)  # targets that differ per node, so that a mean is not any other statistic
    rec.targets = [p + rng.normal(0.0, 1e-3, len(p)) for p in rec.targets]
    fig = tip_tracking_figure(rec)
    assert len(fig.axes) == 4  # x, y, z, error
    t = np.asarray(rec.times)
    T, P = np.asarray(rec.targets) * 1e3, np.asarray(rec.actual) * 1e3
    for ax, axis in zip(fig.axes, "xyz"):
        rows = [r for r, lab in enumerate(rec.target_labels) if lab.endswith("." + axis)]
        assert len(rows) == 9
        target, actual = _lines(ax, "target:")[axis], _lines(ax, "actual:")[axis]
        np.testing.assert_allclose(target.get_xdata(), t, rtol=0, atol=1e-15)
        np.testing.assert_allclose(target.get_ydata(), T[:, rows].mean(axis=1), rtol=0, atol=1e-12)
        np.testing.assert_allclose(actual.get_ydata(), P[:, rows].mean(axis=1), rtol=0, atol=1e-12)
        assert target.get_linestyle() == "--" and actual.get_linestyle() == "-"
        assert ax.get_ylabel() == f"{axis} (mm)"
        assert _gid(ax, f"actual-range:{axis}")
    # the targets move (upward bending lifts the tip) so target and actual differ from rest
    assert np.ptp(_lines(fig.axes[2], "target:")["z"].get_ydata()) > 0.1
    (err,) = _gid(fig.axes[3], "error")
    np.testing.assert_allclose(err.get_ydata(), rec.node_errors() * 1e3, rtol=0, atol=1e-12)
    assert "mm" in fig.axes[3].get_ylabel() and fig.axes[3].get_xlabel() == "time (s)"


def test_tip_tracking_shows_only_the_tracked_axes(tracked):
    rec = copy.deepcopy(tracked)
    rows = [r for r, lab in enumerate(rec.target_labels) if lab.endswith(".y")]
    rec.target_labels = [rec.target_labels[r] for r in rows]
    rec.target_nodes = np.asarray(rec.target_nodes)[rows]
    rec.targets = [np.asarray(p)[rows] for p in rec.targets]
    rec.actual = [np.asarray(p)[rows] for p in rec.actual]
    fig = tip_tracking_figure(rec)
    assert [ax.get_ylabel() for ax in fig.axes] == ["y (mm)", "RMS error (mm)"]


# -- activations ------------------------------------------------------------------------------
def test_activation_figure_one_line_per_exciter_with_its_data(record):
    fig = activations_figure(record)
    ax = fig.axes[0]
    lines = _lines(ax, "activation:")
    assert list(lines) == [n for n in record.exciter_names if n in ("UL_L", "VERT_R")] + \
        [n for n in record.exciter_names if n not in ("UL_L", "VERT_R")]  # idle ones drawn first, beneath
    assert set(lines) == set(record.exciter_names) and len(ax.lines) == len(record.exciter_names)
    A = np.asarray(record.activations)
    for j, name in enumerate(record.exciter_names):
        ln = lines[name]
        y = np.asarray(ln.get_ydata())
        np.testing.assert_allclose(y[:-1], 100 * A[:, j], rtol=0, atol=1e-12)  # in %
        assert y[-1] == y[-2]  # the last step's value held to the end time
        np.testing.assert_allclose(ln.get_xdata(), record.times, rtol=0, atol=0)
        assert ln.get_drawstyle() == "steps-post"
        assert (ln.get_linestyle() == "--") == name.endswith("_R")
        idle = name in ("UL_L", "VERT_R")
        assert to_hex(ln.get_color()) == (INACTIVE_COLOUR if idle else group_colour(name))
    assert to_hex(lines["LL_L"].get_color()) == to_hex(lines["LL_R"].get_color())  # the sides share a colour
    legend = " ".join(t.get_text() for t in fig.legends[0].get_texts())
    assert "inactive" in legend and "UL_L" in legend and "VERT_R" in legend
    assert ax.get_ylabel() == "activation (%)" and ax.get_xlabel() == "time (s)"


# -- posture ----------------------------------------------------------------------------------
def test_posture_colours_fibres_by_segment_activation(model, record):
    seg = model.muscles.segments(model.mesh)
    E = model.muscles.excitation_matrix(seg)
    step = 6
    fig = posture_figure(model, record, step=step)
    views = [ax for ax in fig.axes if _gid(ax, "fibres")]
    assert len(views) == 2
    lateral, front = views
    x = np.asarray(record.positions[step]) * 1e3
    a_seg = E @ np.asarray(record.activations[step - 1])  # the step that ended at this state
    assert np.ptp(a_seg) > 0.1
    for ax, (h, v) in ((lateral, (0, 2)), (front, (1, 2))):
        (fib,) = _gid(ax, "fibres")
        assert isinstance(fib, LineCollection)
        np.testing.assert_allclose(fib.get_array(), a_seg, rtol=0, atol=1e-15)
        assert (fib.norm.vmin, fib.norm.vmax) == (0.0, 1.0)
        np.testing.assert_allclose(np.asarray(fib.get_segments()), x[seg.nodes][:, :, [h, v]], rtol=0, atol=1e-12)
        assert ax.get_aspect() == 1.0 and "(mm)" in ax.get_xlabel() and "(mm)" in ax.get_ylabel()
        (goal,) = _gid(ax, "target positions")
        (dots,) = _gid(ax, "actual positions")
        tip = np.asarray(record.target_nodes)[::3]
        np.testing.assert_allclose(dots.get_xdata(), x[tip, h], rtol=0, atol=1e-12)
        target = np.asarray(record.targets[step]).reshape(-1, 3) * 1e3  # rows n.x, n.y, n.z per node
        np.testing.assert_allclose(goal.get_xdata(), target[:, h], rtol=0, atol=1e-12)
        np.testing.assert_allclose(goal.get_ydata(), target[:, v], rtol=0, atol=1e-12)
        assert _gid(ax, "rest")[0].get_segments()  # the rest outline is drawn
    assert front.get_xlim()[0] < front.get_xlim()[1]  # the beam's tip is at +x: seen along −x, y not reversed
    rest = posture_figure(model, record, step=0)
    assert not np.any(_gid(rest.axes[0], "fibres")[0].get_array())  # nothing acted before the first step


def test_posture_rejects_a_model_with_other_exciters(model, record):
    other = beam(divisions=(6, 2, 2))
    other.muscles = other.muscles.with_exciters([Exciter.of_groups("ALL", *(g.name for g in other.muscles.groups))])
    with pytest.raises(HydrostatError, match="exciters"):
        posture_figure(other, record)
    with pytest.raises(HydrostatError, match="outside the run"):
        posture_figure(model, record, step=STEPS + 1)


# -- peak activation table ------------------------------------------------------------------------
def _table(text):
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in text.strip().splitlines()]
    return rows[0], rows[2:]


def test_the_views_name_their_axes_and_a_plain_tuple_still_serves(model, record):
    """A panel's view is a View (fields by name); a 5-tuple in the same order draws the same panel."""
    import matplotlib.pyplot as plt
    from hydrostat.output.figures import PostureView

    view = lateral_view("side")
    assert isinstance(view, View) and (view.title, view.horizontal, view.vertical, view.reversed) == ("side", 0, 2, False)
    np.testing.assert_array_equal(view.direction, [0.0, 1.0, 0.0])
    seg = model.muscles.segments(model.mesh)
    rest = model.mesh.nodes * 1e3
    faces, _ = model.mesh.surface_faces()
    from matplotlib.colors import Normalize

    fig, axes = plt.subplots(1, 2)
    try:
        panels = [PostureView(ax, v, rest, seg.nodes, faces, Normalize(0, 1), "viridis", "rest")
                  for ax, v in zip(axes, (view, tuple(view)))]
        for p in panels:
            p.update(rest, np.zeros(len(seg.nodes)), rest[:1], rest[:1])
        a, b = (np.asarray(p.surface.get_paths()[0].vertices) for p in panels)
        np.testing.assert_array_equal(a, b)
        assert (panels[0].h, panels[0].v, panels[0].flip) == (panels[1].h, panels[1].v, panels[1].flip) == (0, 2, False)
        assert [ax.get_title() for ax in axes] == ["side", "side"]
    finally:
        plt.close(fig)


def test_peak_table_bilateral_and_unilateral_rows():
    bilateral = {name: (k + 1) / 20 for k, name in enumerate(MUSCLE_ORDER)}  # 5 %, 10 %, … 55 %
    unilateral = {f"{name}_{side}": (0.01 if side == "L" else 0.9) * (k + 1) / 11
                  for k, name in enumerate(MUSCLE_ORDER) for side in "LR"}
    unilateral["STY_L"] = 0.777
    text, fig = peak_activation_table([("protrusion", bilateral), ("left-lateral-bending", unilateral)],
                                      decimals=1)
    header, rows = _table(text)
    assert header == ["task", *MUSCLE_ORDER]
    assert [r[0] for r in rows] == ["protrusion", "left-lateral-bending (left)", "left-lateral-bending (right)"]
    assert rows[0][1:] == [f"{5 * (k + 1):.1f}" for k in range(11)]
    assert rows[1][1 + MUSCLE_ORDER.index("STY")] == "77.7"
    assert rows[1][1] == f"{100 * 0.01 / 11:.1f}" and rows[2][1] == f"{100 * 0.9 / 11:.1f}"
    assert rows[2][-1] == f"{90.0:.1f}"  # SL_R
    (im,) = fig.axes[0].images
    M = np.asarray(im.get_array())
    assert M.shape == (3, 11)
    np.testing.assert_allclose(M[0], [5.0 * (k + 1) for k in range(11)], rtol=0, atol=1e-12)
    assert M[1, MUSCLE_ORDER.index("STY")] == pytest.approx(77.7)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert "77.7" in texts and len(texts) == 33
    assert [t.get_text() for t in fig.axes[0].get_yticklabels()] == [r[0] for r in rows]


def test_peak_table_takes_records_and_summaries_and_rejects_unknown_layouts(tracked):
    beam_order = ("UL", "LL", "TRANS", "VERT")
    text, _ = peak_activation_table([tracked, tracked.summary()], exciter_order=beam_order)
    _, rows = _table(text)
    peaks = tracked.peak_activation()
    assert [r[0] for r in rows] == ["upward-bending (left)", "upward-bending (right)"] * 2
    assert rows[0][1] == f"{100 * peaks['UL_L']:.0f}" and rows[1][1] == f"{100 * peaks['UL_R']:.0f}"
    assert rows[0][3] == rows[1][3] == f"{100 * peaks['TRANS']:.0f}"  # an unsided exciter drives both sides
    with pytest.raises(HydrostatError, match="UL_L.*not one of the muscles"):
        peak_activation_table([tracked])  # the beam's exciters are not the tongue's eleven muscles
    with pytest.raises(HydrostatError, match="fractions"):
        peak_activation_table([("protrusion", {"GGP": 45.0})])
    with pytest.raises(HydrostatError, match="both bilateral and split"):
        peak_activation_table([("mixed", {"GGP": 0.1, "GGP_L": 0.2})])
    text, _ = peak_activation_table([("few", {"GGP": 0.5})])
    assert _table(text)[1][0][1:3] == ["50", "–"]  # a muscle the run lacks


# -- animation and files ----------------------------------------------------------------------------
def test_animation_writes_a_gif_with_the_expected_frames(model, record, tmp_path):
    path = animate(model, record, tmp_path / "movement.gif", every=3, progress=False)
    assert path == tmp_path / "movement.gif" and path.stat().st_size > 0
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == 5  # states 0, 3, 6, 9 and the last one, 10
    assert [p.name for p in tmp_path.iterdir()] == ["movement.gif"]  # no temporary file left
    with pytest.raises(HydrostatError, match=".gif or .mp4"):
        animate(model, record, tmp_path / "movement.avi", progress=False)


def test_save_run_figures_writes_every_file(model, record, tmp_path):
    out = tmp_path / "run"
    paths = save_run_figures(model, record, out, dpi=60, progress=False)
    assert set(paths) == {"tip_tracking", "activations", "posture", "posture_final", "movement"}
    for name, p in paths.items():
        assert p.parent == out and p.stat().st_size > 0
        with Image.open(p) as im:
            assert im.format == ("GIF" if name == "movement" else "PNG")
    assert sorted(p.name for p in out.iterdir()) == ["activations.png", "movement.gif", "posture.png",
                                                     "posture_final.png", "tip_tracking.png"]
    with Image.open(paths["movement"]) as im:
        assert im.n_frames == STEPS + 1


def test_the_peak_heat_map_names_its_model_when_given():
    peaks = {name: 0.1 for name in MUSCLE_ORDER}
    assert peak_activation_table([("protrusion", peaks)])[1]._suptitle.get_text().endswith("muscle (%)")
    _, fig = peak_activation_table([("protrusion", peaks)], model="the built-in tongue")
    assert fig._suptitle.get_text() == "peak activation per task and muscle (%): the built-in tongue"
