"""Marker tasks from a task file and a CSV: reading, resampling, tracking on the beam, bad input."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hydrostat.control.controller import ControllerSettings
from hydrostat.data.errors import DataFileError
from hydrostat.data.modelfile import _toml, write_model
from hydrostat.data.taskfile import read_task, read_trajectories
from hydrostat.fe.step import Simulator
from hydrostat.output.run import track
from problems import get_model
from problems.files import exciter_set_names, model_and_task
from problems.tasks import controller_defaults, get_task


def write_csv(path: Path, times, names, positions, unit: str | None = None, scale: float = 1.0) -> Path:
    """CSV ``time, <name>.x, .y, .z …`` of positions (K, n, 3) in metres, written × ``scale``."""
    suffix = f" [{unit}]" if unit else ""
    rows = [",".join(["time"] + [f"{n}.{c}{suffix}" for n in names for c in "xyz"])]
    for t, p in zip(times, positions):
        rows.append(",".join([repr(float(t))] + [repr(float(v)) for v in (np.asarray(p) * scale).ravel()]))
    path.write_text("\n".join(rows) + "\n")
    return path


def write_task(path: Path, csv_name: str, markers: list[dict], **top) -> Path:
    lines = [f"trajectories = {_toml(csv_name)}"] + [f"{k} = {_toml(v)}" for k, v in top.items()]
    for m in markers:
        lines.append("\n[[marker]]")
        lines += [f"{k} = {_toml(v)}" for k, v in m.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def beam():
    return get_model("beam", divisions=(6, 2, 2))


def node_task_files(tmp_path: Path, beam, rate=250.0, nodes=None, **top):
    """The beam's upward-bending task as markers at (the rest positions of) its tip nodes, sampled at ``rate``."""
    task = get_task("upward-bending", beam)
    nodes = task.nodes if nodes is None else nodes
    sel = [list(task.nodes).index(n) for n in nodes]
    t = np.arange(0.0, task.duration + 1e-9, 1.0 / rate)
    names = [f"n{n}" for n in nodes]
    write_csv(tmp_path / "ema.csv", t, names, task.position(t)[:, sel])
    markers = [{"name": f"n{n}", "position": beam.mesh.nodes[n].tolist()} for n in nodes]
    return task, write_task(tmp_path / "task.toml", "ema.csv", markers, **top)


def test_spline_reproduces_a_cubic_and_its_derivative(tmp_path, beam):
    X = beam.mesh.nodes[beam.node_sets["tip"][0]]
    t = np.linspace(0, 0.4, 21)
    path = beam.mesh.nodes[beam.mesh.elements[5]].mean(axis=0)
    pos = path + np.outer(1e-3 * (t ** 3 - t), [1.0, 0.5, -0.2])
    write_csv(tmp_path / "c.csv", t, ["m"], pos[:, None, :])
    write_task(tmp_path / "t.toml", "c.csv", [{"name": "m", "position": path.tolist()}])
    task = read_task(tmp_path / "t.toml", beam)
    s = np.linspace(0, 0.4, 57)
    want = path + np.outer(1e-3 * (s ** 3 - s), [1.0, 0.5, -0.2])
    assert np.allclose(task.position(s)[:, 0], want, atol=1e-15)
    assert np.allclose(task.velocity(s)[:, 0], np.outer(1e-3 * (3 * s ** 2 - 1), [1.0, 0.5, -0.2]), atol=1e-12)
    assert np.allclose(task.position(1.0), want[-1])  # held after the last sample
    assert X.shape == (3,)


def test_task_from_csv_at_250_hz_tracks_like_the_node_task(tmp_path, beam):
    steps = 30
    settings = ControllerSettings(**controller_defaults(beam))
    node_task, file = node_task_files(tmp_path, beam, rate=250.0)
    mtask = read_task(file, beam)
    assert mtask.targets().support.shape == (3 * len(node_task.nodes), 8)
    r_nodes = track(Simulator(beam), node_task, settings=settings, steps=steps, progress=False)
    r_marks = track(Simulator(beam), mtask, settings=settings, steps=steps, progress=False)
    e_nodes, e_marks = r_nodes.rms_tip_error, r_marks.rms_tip_error
    assert r_marks.target_labels[0] == f"n{node_task.nodes[0]}.x"
    assert len(np.unique(r_marks.target_nodes)) == len(node_task.nodes)  # one point per marker
    assert e_marks == pytest.approx(e_nodes, rel=0.05, abs=2e-5)
    assert np.allclose(r_marks.activations, r_nodes.activations, atol=0.02)


def test_axes_and_weights(tmp_path, beam):
    tip = beam.node_sets["tip"][:2]
    _, file = node_task_files(tmp_path, beam, nodes=tip)
    text = file.read_text().replace(f'name = "n{tip[1]}"', f'name = "n{tip[1]}"\naxes = "xz"\nweight = 4.0')
    file.write_text(text)
    task = read_task(file, beam)
    t = task.targets()
    assert list(t.labels) == [f"n{tip[0]}.x", f"n{tip[0]}.y", f"n{tip[0]}.z", f"n{tip[1]}.x", f"n{tip[1]}.z"]
    assert task.reference(0.3).shape == (5,)
    ctl = task.controller(Simulator(beam))
    assert ctl.terms[0].node_weights[int(task.ids[1])] == 4.0
    # the same weights in every controller's default terms: horizon stages and the whole movement
    from hydrostat.control.horizon import HorizonController, HorizonSettings
    from hydrostat.control.trajectory import TrajectoryProblem

    hc = HorizonController.for_task(Simulator(beam), task, horizon=HorizonSettings(n_stages=2), n_steps=4)
    pb = TrajectoryProblem(Simulator(beam), task, steps=4)
    for terms in (hc.terms, pb.terms):
        assert terms[0].quantity == "position" and terms[0].node_weights == {int(task.ids[0]): 1.0,
                                                                              int(task.ids[1]): 4.0}


def _blank(lines, t0, t1, columns=slice(4, 7)):
    """Empty the cells ``columns`` of the rows with t0 < time < t1 (NaN for one marker's coordinates)."""
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        if t0 < float(cells[0]) < t1:
            cells[columns] = ["nan" if i % 2 else "" for i in range(3)]
        out.append(",".join(cells))
    return "\n".join(out)


@pytest.mark.parametrize("t0, t1, match", [
    (0.2, 0.21, None),  # a few missing samples: a short gap is interpolated over
    (0.2, 0.4, r"ema\.csv: marker n\d+ has no sample from t = 0\.2 s to t = 0\.4 s"),
    (-1.0, 0.3, r"ema\.csv: marker n\d+ has no sample from t = 0 s to t = 0\.3"),
])
def test_nan_and_gaps(tmp_path, beam, t0, t1, match):
    tip = beam.node_sets["tip"][:2]
    _, file = node_task_files(tmp_path, beam, nodes=tip)
    csv = tmp_path / "ema.csv"
    csv.write_text(_blank(csv.read_text().splitlines(), t0, t1))
    if match is None:
        task = read_task(file, beam)
        assert np.isfinite(task.position(np.linspace(0, 1, 101))).all()
    else:
        with pytest.raises(DataFileError, match=match):
            read_task(file, beam)


def test_bad_inputs_name_the_item(tmp_path, beam):
    tip = beam.node_sets["tip"][:2]
    _, file = node_task_files(tmp_path, beam, nodes=tip)
    csv = tmp_path / "ema.csv"
    good = csv.read_text()
    lines = good.splitlines()
    name = f"n{tip[1]}"

    def fails(match):
        with pytest.raises(DataFileError, match=match):
            read_task(file, beam)

    csv.write_text(good.replace(f"{name}.y,", f"{name}.w,"))
    fails(rf"ema\.csv, line 1: missing column '{name}\.y' \(marker {name}\)")
    csv.write_text("\n".join(lines[:5] + [lines[7], lines[6]] + lines[8:]))
    fails(r"ema\.csv, line 7: time 0\.02 does not increase")
    head = lines[0].split(",")
    head = [h + (" [mm]" if i == 1 else " [m]" if i > 1 else "") for i, h in enumerate(head)]
    csv.write_text("\n".join([",".join(head)] + lines[1:]))
    fails(r"mixed units: column .* is in m, .* in mm|mixed units: column .* is in mm, .* in m")
    cells = lines[3].split(",")
    csv.write_text("\n".join(lines[:3] + [",".join(cells[:2] + [""] + cells[3:])] + lines[4:]))
    fails(rf"ema\.csv, line 4: marker n{tip[0]} has some coordinates missing at t = 0\.008 s")
    csv.write_text("\n".join(lines[:3] + [lines[3].split(",")[0] + ",1.2.3," + ",".join(lines[3].split(",")[2:])]
                             + lines[4:]))
    fails(rf"ema\.csv, line 4, column n{tip[0]}\.x: not a number")
    # wrong unit: rest positions in millimetres, declared (by default) as metres, lie far outside
    csv.write_text(good)
    text = file.read_text()
    for n in tip:
        text = text.replace(_toml(beam.mesh.nodes[n].tolist()), _toml((1e3 * beam.mesh.nodes[n]).tolist()))
    file.write_text(text)
    fails(rf"task\.toml, marker\[0\]: marker n{tip[0]} at .* is outside the mesh")
    # trajectories in mm declared as m: the first sample is far from the rest position
    _, file = node_task_files(tmp_path, beam, nodes=tip)
    t = np.linspace(0, 0.1, 11)
    write_csv(csv, t, [f"n{n}" for n in tip], np.repeat(beam.mesh.nodes[tip][None], len(t), 0), scale=1e3)
    fails(r"task\.toml, unit: marker .* trajectory starts .* is the unit \('m'\) right")
    write_csv(csv, t, [f"n{n}" for n in tip], np.repeat(beam.mesh.nodes[tip][None], len(t), 0), unit="mm", scale=1e3)
    assert read_task(file, beam).samples.shape == (11, 2, 3)  # declared in the header: fine
    file.write_text(file.read_text().replace('name = "n', 'name = "m', 1))
    fails(r"missing column 'm")


def test_marker_outside_and_bad_marker_keys(tmp_path, beam):
    _, file = node_task_files(tmp_path, beam, nodes=beam.node_sets["tip"][:1])
    good = file.read_text()
    file.write_text(good.replace("position = [", "position = [1.0, 1.0, 1.0]\n#["))
    with pytest.raises(DataFileError, match=r"marker n\d+ at \[1\.0, 1\.0, 1\.0\] m is outside the mesh"):
        read_task(file, beam)
    file.write_text(good.replace("position = [", "element = 999\nxi = [0, 0, 0]\n#["))
    with pytest.raises(DataFileError, match=r"marker n\d+: element 999 is not in the mesh"):
        read_task(file, beam)
    file.write_text(good + "colour = 1\n")
    with pytest.raises(DataFileError, match=r"marker\[0\]\.colour: unknown key"):
        read_task(file, beam)
    file.write_text(good.replace("trajectories", "trajectory"))
    with pytest.raises(DataFileError, match=r"task\.toml, trajectory: unknown key"):
        read_task(file, beam)


_cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr), st.just(""),
                  st.text(alphabet="0123456789.eE+-nax ", max_size=6))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=st.lists(st.lists(_cell, min_size=0, max_size=5), max_size=6),
       header=st.lists(st.sampled_from(["time", "a.x", "a.y", "a.z", "a.x [mm]", "time (ms)", "b.x", "time [h]"]),
                       max_size=5))
def test_csv_fuzz_raises_only_file_errors(tmp_path_factory, rows, header):
    path = tmp_path_factory.mktemp("fuzz") / "f.csv"
    path.write_text("\n".join([",".join(header)] + [",".join(r) for r in rows]))
    try:
        t, X = read_trajectories(path, ["a"], "m", max_gap=1e9)
    except DataFileError as e:
        assert "f.csv" in str(e)
    else:
        assert np.isfinite(t).all() and (np.diff(t) > 0).all() and X.shape == (len(t), 1, 3)
        assert math.isclose(t[0], 0.0)


def one_marker_task(tmp_path: Path, beam, marker: dict | None = None, **top) -> Path:
    """task.toml + ema.csv of one marker at a tip node; ``marker`` replaces how the marker is placed."""
    n = beam.node_sets["tip"][0]
    _, file = node_task_files(tmp_path, beam, nodes=[n])
    place = {"position": beam.mesh.nodes[n].tolist()} if marker is None else marker
    return write_task(file, "ema.csv", [{"name": f"n{n}", **place}], **top)


def test_relative_must_be_a_boolean(tmp_path, beam):
    with pytest.raises(DataFileError, match=r"task\.toml, relative: must be true or false, got 'false'"):
        read_task(one_marker_task(tmp_path, beam, relative="false"), beam)
    file = one_marker_task(tmp_path, beam, relative=True)
    csv = tmp_path / "ema.csv"
    rows = [r.split(",") for r in csv.read_text().splitlines()]
    csv.write_text("\n".join([",".join(rows[0])] + [",".join([r[0]] + [repr(float(v) + 0.5) for v in r[1:]])
                                                    for r in rows[1:]]))
    rest = beam.mesh.nodes[beam.node_sets["tip"][0]]
    assert np.allclose(read_task(file, beam).samples[0, 0], rest)  # moved to start at the rest position


def test_rows_need_the_headers_field_count(tmp_path, beam):
    file = one_marker_task(tmp_path, beam)
    csv = tmp_path / "ema.csv"
    lines = csv.read_text().splitlines()
    t = lines[4].split(",")[0]
    csv.write_text("\n".join(lines[:4] + [f"{t},0.5,0.06,0,0"] + lines[5:]))
    with pytest.raises(DataFileError, match=r"ema\.csv, line 5: 5 fields, but the header \(line 1\) has 4"):
        read_task(file, beam)
    csv.write_text("\n".join(lines[:4] + [t] + lines[5:]))
    with pytest.raises(DataFileError, match=r"ema\.csv, line 5: 1 field, but the header \(line 1\) has 4"):
        read_task(file, beam)
    csv.write_text("\n".join(lines[:4] + [f"{t},,,"] + lines[5:]))  # empty cells: a missing sample
    task = read_task(file, beam)
    assert np.isnan(task.samples[3]).all() and np.isfinite(task.position(float(t))).all()


def test_a_column_without_a_name_is_refused_where_it_holds_values(tmp_path):
    """Nobody reads an unnamed column: its values would drop out unseen. An empty one (a spreadsheet's
    trailing separator) is passed over."""
    csv = tmp_path / "tr.csv"
    csv.write_text("time,tip.x,tip.y,tip.z,\n0,0,0,0,\n0.01,0,0,0.001,\n")
    t, X = read_trajectories(csv, ["tip"])
    np.testing.assert_array_equal(X[:, 0, 2], [0.0, 0.001])
    csv.write_text("time,tip.x,,tip.y,tip.z\n0,0,,0,0\n0.01,0,9,0,0.001\n")
    with pytest.raises(DataFileError, match=r"tr\.csv, line 3: column 3 \(after 'tip\.x'\) has values but no name"):
        read_trajectories(csv, ["tip"])


def test_every_weight_zero_is_refused(tmp_path, beam):
    tip = beam.node_sets["tip"][:2]
    _, file = node_task_files(tmp_path, beam, nodes=tip)
    good = file.read_text()
    file.write_text(good.replace(f'name = "n{tip[0]}"', f'name = "n{tip[0]}"\nweight = 0'))
    assert list(read_task(file, beam).weights) == [0.0, 1.0]  # one marker only watched: fine
    file.write_text(good.replace('name = "n', 'weight = 0.0\nname = "n'))
    with pytest.raises(DataFileError, match=r"task\.toml, marker: every marker has weight 0: nothing would be tracked"):
        read_task(file, beam)


@pytest.mark.parametrize("marker, match", [
    ({"node": True}, r"marker\[0\]\.node: marker n\d+: must be a node index, got True"),
    ({"position": [True, 0.0, 0.0]}, r"marker\[0\]\.position: marker n\d+: must be 3 numbers, got \[True, "),
    ({"element": 0, "xi": [True, 0.0, 0.0]}, r"marker\[0\]\.xi: marker n\d+: needs 3 natural coordinates"),
])
def test_booleans_are_not_numbers(tmp_path, beam, marker, match):
    with pytest.raises(DataFileError, match=r"task\.toml, " + match):
        read_task(one_marker_task(tmp_path, beam, marker), beam)


@pytest.mark.parametrize("duration", [math.inf, -math.inf, math.nan])
def test_duration_must_be_finite(tmp_path, beam, duration):
    with pytest.raises(DataFileError, match=r"task\.toml, duration: must be a finite positive number of seconds"):
        read_task(one_marker_task(tmp_path, beam, duration=duration), beam)


@pytest.mark.parametrize("xi", [["a", 0.0, 0.0], [[1], 0, 0], [0.0, 0.0], [0.0, 0.0, 0.0, 0.0], "000"])
def test_xi_must_be_three_numbers(tmp_path, beam, xi):
    with pytest.raises(DataFileError, match=r"task\.toml, marker\[0\]\.xi: marker n\d+: needs 3 natural "
                                            r"coordinates \(numbers in \[−1, 1\]\), got"):
        read_task(one_marker_task(tmp_path, beam, {"element": 0, "xi": xi}), beam)


def test_unknown_exciter_set_names_the_task_file_and_the_sets(tmp_path, beam):
    def fails(file, model, match):
        with pytest.raises(DataFileError, match=match):
            model_and_task(file, model)

    bogus = one_marker_task(tmp_path, beam, exciters="bogus")
    # refused before the model is built: the tongue's builder would name neither the file nor the key
    fails(bogus, "tongue", r"task\.toml, exciters: no exciter set 'bogus' on model tongue; it has: bilateral, "
                           r"unilateral")
    fails(bogus, "beam", r"task\.toml, exciters: no exciter set 'bogus' on model beam; it has a single exciter set, "
                         r"which has no name: remove the key")
    plain = write_model(beam, tmp_path / "plain.toml")
    assert exciter_set_names(str(plain)) == ()
    fails(bogus, str(plain), r"task\.toml, exciters: .* it has a single exciter set, which has no name")
    own = write_model(beam, tmp_path / "own.toml", exciter_sets={"own": (beam.name, beam.muscles.exciters)})
    assert exciter_set_names(str(own)) == ("own",)
    fails(bogus, str(own), r"task\.toml, exciters: no exciter set 'bogus' on model .*own\.toml; it has: own$")
    model, task = model_and_task(one_marker_task(tmp_path, beam, exciters="own"), str(own))
    assert task.exciters == "own" and model.exciter_names == beam.exciter_names
    fails(one_marker_task(tmp_path, beam, exciters=1), "tongue", r"task\.toml, exciters: must be the name of an "
                                                                 r"exciter set, got 1")


@pytest.mark.parametrize("value", [5, True, ""])
def test_trajectories_must_name_a_file(tmp_path, beam, value):
    file = one_marker_task(tmp_path, beam)
    file.write_text(file.read_text().replace('trajectories = "ema.csv"', f"trajectories = {_toml(value)}"))
    with pytest.raises(DataFileError, match=r"task\.toml, trajectories: must be the CSV file's name"):
        read_task(file, beam)


def test_a_task_asking_for_another_exciter_set_than_the_model_was_built_with_is_refused(tmp_path, beam):
    """read_task / get_task with a model in hand: the model records the set it was built with, and a task
    file asking for another one is refused by key and says how to build the model (it was ignored, and the
    run used the model's set)."""
    two = write_model(beam, tmp_path / "two.toml", exciter_sets={"own": (beam.name, beam.muscles.exciters),
                                                                 "other": (beam.name, beam.muscles.exciters)})
    own = get_model(str(two), exciters="own")
    assert own.source["exciters"] == "own"
    assert get_model(str(two)).source["exciters"] == "own"  # (the file's first set, its default)
    with pytest.raises(DataFileError, match=r"task\.toml, exciters: the task asks for exciter set 'other', model "
                                            r".* was built with 'own': build it with problems\.get_model_with_"
                                            r"exciters\(spec, 'other'\)"):
        get_task(str(one_marker_task(tmp_path, beam, exciters="other")), own)
    assert read_task(one_marker_task(tmp_path, beam, exciters="own"), own).exciters == "own"
    tongue = get_model("tongue")
    assert tongue.source["exciters"] == "bilateral"
    with pytest.raises(DataFileError, match=r"exciters: the task asks for exciter set 'unilateral', model "
                                            r"tongue_bilateral was built with 'bilateral'"):
        read_task(one_marker_task(tmp_path, beam, exciters="unilateral"), tongue)
    model, task = model_and_task(one_marker_task(tmp_path, beam, exciters="other"), str(two))
    assert model.source["exciters"] == "other" and task.exciters == "other"
