"""Reference tasks (problems/tasks.py, SPEC §4): interpolation, target velocities, probe files.

Tests marked ``artisynth`` read the real probe files under
``$HYDROSTAT_ARTISYNTH_DIR/tasks``: they skip when the variable is unset and
fail when it is set but the files are missing or broken (the ``data_dir``
fixture of test_artisynth.py). The others use synthetic tasks and files.
"""
from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hydrostat.errors import ModelError
from problems.artisynth import ENV_VAR, TIP_NODES, ArtisynthError, ArtisynthFormatError, load_artisynth
from problems.beam import beam
from problems.tasks import (
    BEAM_REFERENCE_LENGTH,
    PROBE_FILES,
    SPEC_MEAN_DISPLACEMENT,
    TASK_EXCITERS,
    TASK_NAMES,
    Task,
    get_task,
    mean_displacements,
    mirror_partners,
    read_probe,
)

SPEC_MM = {"protrusion": (-8.5, 0.0, 0.0), "upward-bending": (17.7, 0.0, 23.6),
           "left-lateral-bending": (4.3, -20.9, None), "right-lateral-bending": (4.3, 20.9, None)}


def _task(rng, n=4, times=(0.0, 0.5, 1.0)) -> Task:
    rest = rng.normal(size=(n, 3)) * 0.01
    deformed = rest + rng.normal(size=(n, 3)) * 0.01
    return Task("t", "bilateral", np.array(times), np.stack([rest, deformed, rest]), 1.0, np.arange(n))


# -- interpolation ---------------------------------------------------------------------
def test_interpolation_hits_keyframes(rng):
    for times in ((0.0, 0.5, 1.0), (0.0, 0.2, 1.0)):
        task = _task(rng, times=times)
        for k, t in enumerate(task.times):
            np.testing.assert_allclose(task.position(t), task.keyframes[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(task.position(task.times), task.keyframes, rtol=0, atol=1e-12)


def test_holds_outside_keyframes_and_never_overshoots(rng):
    task = _task(rng)
    np.testing.assert_array_equal(task.position(-0.3), task.keyframes[0])
    np.testing.assert_array_equal(task.position(7.0), task.keyframes[-1])
    t = np.linspace(0, 1, 401)
    x = task.position(t)
    lo = np.minimum(task.keyframes[0], task.keyframes[1])
    hi = np.maximum(task.keyframes[0], task.keyframes[1])
    assert ((x >= lo - 1e-15) & (x <= hi + 1e-15)).all()  # zero slopes at extremes: no overshoot


def test_same_curve_as_clamped_spline_for_symmetric_keyframes(rng):
    from scipy.interpolate import CubicSpline

    task = _task(rng)
    t = np.linspace(0, 1, 201)
    spline = CubicSpline(task.times, task.keyframes, axis=0, bc_type="clamped")
    np.testing.assert_allclose(task.position(t), spline(t), rtol=0, atol=1e-15)


def test_derivative_zero_at_keyframes_and_c1(rng):
    task = _task(rng)
    for t in (0.0, 0.5, 1.0):
        np.testing.assert_allclose(task.derivative(t), 0.0, atol=1e-12)
    eps = 1e-7
    for t in (0.5, 1.0):  # continuous across keyframes (C¹)
        np.testing.assert_allclose(task.derivative(t - eps), task.derivative(t + eps), atol=1e-5)


def test_velocity_central_difference_second_order(rng):
    task = _task(rng)
    ts = np.array([0.11, 0.27, 0.38, 0.61, 0.83, 0.94])  # spline smooth over [t − h, t + h]
    errs = []
    for h in (1e-2, 5e-3, 2.5e-3, 1.25e-3):
        errs.append(np.abs(task.velocity(ts, h) - task.derivative(ts)).max())
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all(np.abs(ratios - 4.0) < 0.05), ratios  # O(h²): halving h quarters the error


def test_velocity_at_keyframes(rng):
    task = _task(rng)
    d = task.keyframes[1] - task.keyframes[0]
    T = 0.5
    for h in (1e-2, 5e-3):
        # middle keyframe: the movement is symmetric about it, so v* is exactly zero
        np.testing.assert_allclose(task.velocity(0.5, h), 0.0, atol=1e-12)
        # first / last keyframe: held position meets the cubic; v* = O(h) → 0
        s = h / T
        ramp = d * (3 * s**2 - 2 * s**3) / (2 * h)
        np.testing.assert_allclose(task.velocity(0.0, h), ramp, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(task.velocity(1.0, h), -ramp, rtol=1e-9, atol=1e-15)  # returning
    assert np.abs(task.velocity(0.0, 1e-3)).max() < 0.02 * np.abs(task.derivative(0.25)).max()


def test_samples(rng):
    task = _task(rng)
    t, x = task.samples(0.01)
    assert len(t) == 101 and t[0] == 0 and t[-1] == pytest.approx(1.0)
    assert x.shape == (101, 4, 3)
    np.testing.assert_allclose(x[50], task.keyframes[1], atol=1e-12)
    t, _ = task.samples(0.3)
    assert t[-1] == pytest.approx(1.2)  # one step past the end, targets held there
    with pytest.raises(ModelError, match="positive"):
        task.samples(0.0)


def test_task_validation(rng):
    task = _task(rng)
    with pytest.raises(ModelError, match="increasing"):
        dataclasses.replace(task, times=np.array([0.0, 0.5, 0.5]))
    with pytest.raises(ModelError, match="shape"):
        dataclasses.replace(task, keyframes=task.keyframes[:, :, :2])
    with pytest.raises(ModelError, match="exciters"):
        dataclasses.replace(task, exciters="both")


# -- task names and the built-in / fallback targets -------------------------------------------
def test_unknown_task_lists_valid_names():
    with pytest.raises(ModelError) as e:
        get_task("retraction", beam())
    for name in TASK_NAMES:
        assert name in str(e.value)


def test_exciter_sets():
    assert TASK_EXCITERS == {"protrusion": "bilateral", "upward-bending": "bilateral",
                             "left-lateral-bending": "unilateral", "right-lateral-bending": "unilateral"}
    m = beam()
    assert [get_task(n, m).exciters for n in TASK_NAMES] == [TASK_EXCITERS[n] for n in TASK_NAMES]


def test_spec_fallback_tongue_frame(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    m = beam()
    for name in TASK_NAMES:
        task = get_task(name, m, frame="tongue")
        np.testing.assert_array_equal(task.nodes, m.node_sets["tip"])
        np.testing.assert_allclose(task.keyframes[0], m.mesh.nodes[m.node_sets["tip"]])
        np.testing.assert_allclose(task.keyframes[2], task.keyframes[0])
        np.testing.assert_allclose(task.mean_displacement(), SPEC_MEAN_DISPLACEMENT[name], atol=1e-15)
        assert "SPEC" in task.source


def test_beam_analogue(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    m = beam(length=0.12)  # twice the reference length: twice the displacement
    f = 0.12 / BEAM_REFERENCE_LENGTH
    up = get_task("upward-bending", m).mean_displacement()
    np.testing.assert_allclose(up, f * np.array([-17.7e-3, 0, 23.6e-3]), atol=1e-15)  # tip up, pulled back
    left = get_task("left-lateral-bending", m).mean_displacement()
    assert left[1] == pytest.approx(f * 20.9e-3)  # the beam's left is +y
    np.testing.assert_allclose(get_task("right-lateral-bending", m).mean_displacement(), left * [1, -1, 1])
    assert get_task("protrusion", m).mean_displacement()[0] == pytest.approx(f * 8.5e-3)  # along the tip, +x


def test_model_without_tip_set():
    m = dataclasses.replace(beam(), node_sets={})
    with pytest.raises(ModelError, match="'tip' node set"):
        get_task("protrusion", m)


def test_mirror_partners():
    rest = np.array([[0, -1, 0], [0, 0, 1], [0, 1, 0], [1, 2, 0], [1, -2, 0]], dtype=float)
    np.testing.assert_array_equal(mirror_partners(rest), [2, 1, 0, 4, 3])
    with pytest.raises(ModelError, match="mirror partner"):
        mirror_partners(rest[:4])


# -- synthetic probe files ---------------------------------------------------------------------
SYNTH = (
    b"# synthetic task probe: 2 targets\n"
    b"0 1.0 1.0\r\n"
    b"Cubic 6 explicit\r\n"
    b"\n"
    b"0.0  0.05 -0.01 0.09   0.05 0.01 0.09\r\n"
    b"0.5  0.04 -0.01 0.09   0.04 0.01 0.09  # protruded \xe9\r\n"
    b"1.0  0.05 -0.01 0.09   0.05 0.01 0.09\r\n"
    b"5.0  0.05 -0.01 0.09   0.05 0.01 0.09\r\n"
)


def test_synthetic_probe_tolerates_crlf_latin1_comments(tmp_path):
    p = tmp_path / "p.txt"
    p.write_bytes(SYNTH)
    probe = read_probe(p, n_values=6)
    assert (probe.start, probe.stop, probe.scale, probe.interpolation) == (0.0, 1.0, 1.0, "Cubic")
    np.testing.assert_array_equal(probe.times, [0, 0.5, 1.0, 5.0])
    np.testing.assert_array_equal(probe.lines, [5, 6, 7, 8])
    assert probe.values[1, 0] == 0.04 and probe.active().tolist() == [True, True, True, False]


def test_probe_integer_start_stop_are_nanoseconds(tmp_path):
    p = tmp_path / "p.txt"
    p.write_bytes(b"0 2000000000 1.0\nLinear 1 0.5\n1\n2\n3\n")
    probe = read_probe(p)
    assert probe.stop == pytest.approx(2.0) and probe.interpolation == "Linear"
    np.testing.assert_array_equal(probe.times, [0, 0.5, 1.0])  # implicit times from the step


def _edit_line(data: bytes, number: int, new: bytes) -> bytes:
    lines = data.split(b"\n")
    lines[number - 1] = new
    return b"\n".join(lines)


@pytest.mark.parametrize("line, new, message", [
    (6, b"0.5  0.04 -0.01 0.09   0.04 0.01", "expected 7 numbers"),           # truncated row
    (6, b"0.5  0.04 -0.01 0.09   0.04 zero 0.09", "value 5 must be a number"),  # non-number
    (6, b"0.5  0.04 -0.01 0.09   0.04 0.01 1e999", "not finite"),
    (7, b"0.4  0.05 -0.01 0.09   0.05 0.01 0.09", "does not increase"),      # decreasing time
    (6, b"0.0  0.04 -0.01 0.09   0.04 0.01 0.09", "does not increase"),      # repeated time
    (2, b"0 1.0", "header must be"),
    (2, b"1.0 0.5 1.0", "not after start"),
    (3, b"Quintic 6 explicit", "unknown interpolation"),
    (3, b"Cubic 6.5 explicit", "number of values"),
    (3, b"Cubic 9 explicit", "expected 6"),
])
def test_malformed_probe_names_file_and_line(tmp_path, line, new, message):
    p = tmp_path / "leftbend_final.txt"
    p.write_bytes(_edit_line(SYNTH, line, new + b"\r"))
    with pytest.raises(ArtisynthFormatError, match=f"^leftbend_final.txt line {line}: .*{message}") as e:
        read_probe(p, n_values=6)
    assert e.value.line == line


def test_probe_without_rows_or_file(tmp_path):
    p = tmp_path / "p.txt"
    p.write_bytes(b"0 1.0 1.0\nCubic 6 explicit\n# nothing\n")
    with pytest.raises(ArtisynthFormatError, match="^p.txt: no data rows"):
        read_probe(p)
    with pytest.raises(ArtisynthError, match="cannot read"):
        read_probe(tmp_path / "missing.txt")


_SEP = rb"(\s+)"
GARBAGE = st.one_of(
    st.sampled_from([b"", b"x", b"nan", b"inf", b"-inf", b"1e999", b"-1", b"0", b"99999999999999999999",
                     b"1.5", b"\xe9", b"#", b"explicit", b"Cubic", b"\x85", b"\r", b"0x1p3", b"1_0", b"\xa0"]),
    st.binary(max_size=6),
)


@st.composite
def corrupted(draw):
    lines = SYNTH.split(b"\n")
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "replace", "truncate", "insert", "duplicate", "swap"]))
        parts = re.split(_SEP, lines[i])
        words = [k for k, w in enumerate(parts) if k % 2 == 0 and w]
        if op == "drop" and words:
            parts[draw(st.sampled_from(words))] = b""
            lines[i] = b"".join(parts)
        elif op == "replace" and words:
            parts[draw(st.sampled_from(words))] = draw(GARBAGE)
            lines[i] = b"".join(parts)
        elif op == "truncate":
            lines[i] = lines[i][: draw(st.integers(0, max(len(lines[i]) - 1, 0)))]
        elif op == "insert":
            lines.insert(i, draw(st.one_of(GARBAGE, st.binary(max_size=30))))
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines.insert(i, lines[i])
    return b"\n".join(lines)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corrupted())
def test_corrupt_probe_raises_only_format_errors(tmp_path, data):
    path = tmp_path / "upbend_final.txt"
    path.write_bytes(data)
    try:
        probe = read_probe(path, n_values=6)
    except ArtisynthFormatError as exc:
        assert str(exc).startswith(path.name)
        if exc.line is not None:
            assert str(exc).startswith(f"{path.name} line {exc.line}: ")
            assert 1 <= exc.line <= data.count(b"\n") + 1
    else:
        assert probe.values.shape == (len(probe.times), 6) and np.isfinite(probe.values).all()
        assert (np.diff(probe.times) > 0).all()


# -- the real probe files ---------------------------------------------------------------------
@pytest.mark.artisynth
def test_probe_files_present(data_dir):
    missing = [f for f in PROBE_FILES.values() if not (data_dir / "tasks" / f).is_file()]
    assert not missing, f"{ENV_VAR}={data_dir} lacks tasks/{missing}"


@pytest.mark.artisynth
def test_real_probe_files_parse(data_dir):
    for name, f in PROBE_FILES.items():
        probe = read_probe(data_dir / "tasks" / f, n_values=42)
        assert (probe.start, probe.stop, probe.scale, probe.interpolation) == (0.0, 1.0, 1.0, "Cubic"), f
        assert probe.times[:3].tolist() == [0.0, 0.5, 1.0] and probe.active().sum() == 3, f
        np.testing.assert_array_equal(probe.values[2], probe.values[0])  # back to rest at 1 s


@pytest.fixture(scope="module")
def tongue(data_dir):
    return load_artisynth(data_dir, "bilateral")


@pytest.mark.artisynth
def test_probe_means_reproduce_spec(data_dir):
    means = mean_displacements(data_dir)
    for name, want in SPEC_MM.items():
        got = means[name] * 1e3
        for axis, w in enumerate(want):
            if w is not None:  # SPEC gives no z for lateral bending (the probes: −1.28 mm)
                assert got[axis] == pytest.approx(w, abs=0.1), (name, axis, got)
    assert means["left-lateral-bending"][2] == pytest.approx(-1.279e-3, abs=1e-5)


@pytest.mark.artisynth
def test_artisynth_tasks(data_dir, tongue):
    rest = tongue.mesh.nodes[TIP_NODES]
    for name in TASK_NAMES:
        task = get_task(name, tongue, data_dir)
        assert task.exciters == TASK_EXCITERS[name] and task.duration == 1.0
        np.testing.assert_array_equal(task.times, [0.0, 0.5, 1.0])
        np.testing.assert_array_equal(task.nodes, TIP_NODES)
        np.testing.assert_allclose(task.keyframes[0], rest, atol=1e-12)
        np.testing.assert_allclose(task.keyframes[2], rest, atol=1e-12)


@pytest.mark.artisynth
def test_right_is_mirror_of_left(data_dir, tongue):
    left = get_task("left-lateral-bending", tongue, data_dir)
    right = get_task("right-lateral-bending", tongue, data_dir)
    partner = mirror_partners(tongue.mesh.nodes[TIP_NODES])
    # 338 ↔ 751, 339 ↔ 752, …, 919 and 926 on the midline
    assert dict(zip(TIP_NODES[:8].tolist(), TIP_NODES[partner[:8]].tolist())) == {
        338: 751, 339: 752, 340: 753, 341: 754, 919: 919, 359: 772, 926: 926, 361: 774}
    np.testing.assert_allclose(right.keyframes, left.keyframes[:, partner] * [1, -1, 1], atol=1e-15)
    np.testing.assert_allclose(right.keyframes[0], tongue.mesh.nodes[TIP_NODES], atol=1e-12)  # node i's target
    np.testing.assert_allclose(right.mean_displacement(), left.mean_displacement() * [1, -1, 1], atol=1e-15)
    assert right.mean_displacement()[1] > 0.02  # towards +y, the right


@pytest.mark.artisynth
def test_non_artisynth_model_uses_probe_means(data_dir):
    m = beam()
    task = get_task("upward-bending", m, data_dir, frame="tongue")
    np.testing.assert_allclose(task.mean_displacement(), mean_displacements(data_dir)["upward-bending"])
    assert "probes" in task.source


@pytest.mark.artisynth
def test_artisynth_tasks_need_the_data(tongue, monkeypatch, tmp_path):
    import copy

    monkeypatch.delenv(ENV_VAR, raising=False)
    get_task("protrusion", tongue)  # artisynth:PATH means PATH for the tasks too (issue 11)
    anonymous = copy.copy(tongue)
    anonymous.source = {}  # a model that does not say where its data are
    with pytest.raises(ArtisynthError, match=ENV_VAR):
        get_task("protrusion", anonymous)
    with pytest.raises(ArtisynthError, match="probe files missing"):
        get_task("protrusion", tongue, tmp_path)


@pytest.mark.artisynth
def test_broken_real_probe_names_file_and_line(data_dir, tongue, tmp_path):
    (tmp_path / "tasks").mkdir()
    for f in PROBE_FILES.values():
        (tmp_path / "tasks" / f).write_bytes((data_dir / "tasks" / f).read_bytes())
    p = tmp_path / "tasks" / "upbend_final.txt"
    lines = p.read_bytes().split(b"\n")
    lines[3] = b" ".join(lines[3].split()[:20])  # truncated row: the 0.5 s keyframe, line 4
    p.write_bytes(b"\n".join(lines))
    with pytest.raises(ArtisynthFormatError, match="^upbend_final.txt line 4: expected 43 numbers"):
        get_task("upward-bending", tongue, tmp_path)


def test_one_point_defaults_weigh_effort_against_three_rows_as_the_tasks_do_against_42():
    """A tongue's regulariser for one tracked point is the default's × 3/42 (the motion term sums over rows);
    the beam's own weight, set for its one tip point, is kept."""
    from hydrostat.control.controller import ControllerSettings
    from problems.tasks import controller_defaults, one_point_controller_defaults

    class _Named:
        def __init__(self, name):
            self.name = name

    assert one_point_controller_defaults(_Named("tongue_unilateral"))["w_a"] == ControllerSettings().w_a * 3 / 42
    assert one_point_controller_defaults(_Named("beam")) == controller_defaults(_Named("beam"))


def test_the_drag_controller_is_the_one_point_controller_with_its_defaults_or_the_given_weight():
    """problems.tasks.drag_controller, shared by ``hydrostat live`` and studies/live_drag.py: the one-point
    defaults, ``w_a`` replacing theirs, the step matrix asked for, and the velocity estimate on the clock."""
    from hydrostat.control.controller import ControllerSettings
    from problems.tasks import drag_controller, drag_setup

    model, _, node, _ = drag_setup("tongue")
    controller, reference = drag_controller(model, node)
    assert controller.settings.w_a == ControllerSettings().w_a * 3 / 42
    assert controller.sim.settings.step_matrix == "lagged" and controller.reference_velocity is None
    assert controller.targets.target_nodes.tolist() == [node]
    controller, reference = drag_controller(model, node, velocity_window=0.1)
    assert reference.clock() == controller.sim.state.t == 0.0  # default: the simulated time
    controller, reference = drag_controller(model, node, "current", w_a=0.5, velocity_window=0.2,
                                            clock=lambda: 7.0)
    assert controller.settings.w_a == 0.5 and controller.sim.settings.step_matrix == "current"
    assert reference.velocity_window == 0.2 and reference.clock() == 7.0
    assert controller.reference_velocity == reference.velocity
