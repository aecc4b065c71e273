"""Every boundary validated (issue 11): fuzzed CLI options and settings, activations, edited run
records, resume and replay compatibility, interrupts. Each input is either accepted with its
meaning kept, or refused with a HydrostatError naming the parameter — never a traceback."""
import json
import math
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from hydrostat.cli import main
from hydrostat.control.controller import ControllerSettings
from hydrostat.errors import HydrostatError
from hydrostat.fe.model import Model, RayleighDamping
from hydrostat.fe.step import Simulator, StepSettings
from hydrostat.output.run import RunRecord, RunRecordError, track
from hydrostat.validate import ParameterError
from problems import get_model
from problems.beam import beam
from problems.tasks import get_task

BAD = [float("nan"), float("inf"), -float("inf"), -1.0, -1e-300, 1e300]
numbers = st.one_of(st.sampled_from(BAD + [0.0, 1e-12, 0.3, 1.0, 2.0]), st.floats(allow_nan=True, allow_infinity=True))
junk = st.one_of(numbers, st.sampled_from(["abc", "", "1e", "0x10", "None", "[]", " 5 "]), st.integers(-10, 10),
                 st.booleans(), st.none())
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _run(argv, capsys):
    rc = main(argv)
    return rc, capsys.readouterr()


@pytest.fixture(scope="module")
def beam_run(tmp_path_factory):
    """A 4-step beam run directory (copied by the tests that edit it)."""
    out = tmp_path_factory.mktemp("beam") / "run"
    assert main(["track", "protrusion", "--model", "beam", "--steps", "4", "--quiet", "--no-figures",
                 "--no-frames", "--out", str(out)]) == 0
    return out


# -- numbers on the CLI ----------------------------------------------------------------------
@FAST
@given(option=st.sampled_from(["--wa", "--wm", "--feedback", "--h", "--steps"]), value=numbers)
def test_cli_numbers_are_accepted_meaningfully_or_refused(option, value, tmp_path_factory, capsys):
    out = tmp_path_factory.mktemp("fuzz")
    text = repr(value) if not math.isnan(value) else "nan"
    argv = ["track", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--no-frames", "--out", str(out),
            f"{option}={text}"] + (["--steps", "1"] if option != "--steps" else [])
    ok = {"--wa": lambda v: 0 <= v <= 1e12, "--wm": lambda v: 0 < v <= 1e12, "--feedback": lambda v: 0 < v <= 1e6,
          "--h": lambda v: 1e-6 <= v <= 1.0, "--steps": lambda v: v == 1 or v == 2}[option]
    if option == "--steps" and not (math.isfinite(value) and value in (1.0, 2.0)):
        ok_value = False
    else:
        ok_value = math.isfinite(value) and ok(value)
    if option in ("--steps", "--h") and ok_value and option == "--h" and value < 0.05:
        argv += ["--steps", "1"]
    rc, cap = _run(argv, capsys)
    assert "Traceback" not in cap.err
    if not ok_value:
        assert rc == 2 and option in cap.err, (argv, rc, cap.err)
        return
    if rc == 2:  # accepted by the option check but refused further on: must name why
        assert "hydrostat:" in cap.err
        return
    assert rc in (0, 1), cap.err
    s = json.loads((out / "summary.json").read_text())["settings"]
    key = {"--wa": ("controller", "w_a"), "--wm": ("controller", "w_m"), "--feedback": ("controller", "feedback_time"),
           "--h": ("step", "h")}.get(option)
    if key:
        assert s[key[0]][key[1]] == pytest.approx(value)


@FAST
@given(value=junk)
def test_cli_junk_is_refused_with_the_option_named(value, tmp_path_factory, capsys):
    out = tmp_path_factory.mktemp("junk")
    for option in ("--wa", "--feedback", "--steps"):
        text = str(value)
        rc, cap = _run(["track", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--no-frames",
                        "--out", str(out), "--steps", "1", f"{option}={text}"] if option != "--steps" else
                       ["track", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--no-frames",
                        "--out", str(out), f"--steps={text}"], capsys)
        assert "Traceback" not in cap.err
        if rc == 2:
            assert option in cap.err or "hydrostat:" in cap.err
        else:
            assert rc in (0, 1)


@pytest.mark.parametrize("option, value", [("--grid", "0"), ("--grid", "-0.05"), ("--grid", "nan"),
                                           ("--tol", "0"), ("--tol", "inf"), ("--max-iter", "-1"),
                                           ("--max-iter", "2.5"), ("--steps", "0"), ("--wa", "-1"), ("--wm", "0"),
                                           ("--h", "1e-9"), ("--grid", "0.03"),
                                           ("--decrease-tol", "-1e-4"), ("--decrease-tol", "nan")])
def test_cli_optimise_refuses_bad_numbers_naming_the_option(option, value, tmp_path, capsys):
    """Every numeric option of ``hydrostat optimise`` is checked before any simulation: exit 2, the option
    (or, for a grid that does not divide the movement, the parameter 'grid') named, no traceback."""
    rc, cap = _run(["optimise", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--steps", "4",
                    "--out", str(tmp_path / "run"), f"{option}={value}"], capsys)
    assert rc == 2 and "Traceback" not in cap.err
    assert option in cap.err or (option == "--grid" and "grid" in cap.err)


def test_feedback_off_is_explicit(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["track", "protrusion", "--model", "beam", "--steps", "1", "--quiet", "--no-figures", "--no-frames",
                 "--out", str(out), "--feedback", "off"]) == 0
    assert json.loads((out / "summary.json").read_text())["settings"]["controller"]["feedback_time"] is None
    assert main(["track", "protrusion", "--model", "beam", "--steps", "1", "--quiet", "--out", str(out),
                 "--feedback", "0"]) == 2
    assert "--feedback" in capsys.readouterr().err


# -- numbers through the API ------------------------------------------------------------------
SETTINGS = [
    (ControllerSettings, ("w_m", "w_a", "feedback_time")),
    (StepSettings, ("h", "max_speed", "volume_tolerance", "constraint_iterations", "implicit_tol")),
    (RayleighDamping, ("alpha", "beta")),
]


@FAST
@given(which=st.integers(0, len(SETTINGS) - 1), value=junk, data=st.data())
def test_settings_refuse_bad_numbers_naming_the_parameter(which, value, data):
    cls, fields = SETTINGS[which]
    name = data.draw(st.sampled_from(fields))
    try:
        obj = cls(**{name: value})
    except ParameterError as e:
        assert name in str(e)
        return
    got = getattr(obj, name)
    assert got is None or (isinstance(got, (int, float)) and math.isfinite(got) and got >= 0)


@FAST
@given(value=junk)
def test_model_density_is_checked(value):
    m = beam()
    try:
        model = Model(m.mesh, fixed_nodes=m.fixed_nodes, density=value)
    except ParameterError as e:
        assert "density" in str(e)
    else:  # accepted: converted to the number it spells, in range
        assert isinstance(model.density, float) and 0 < model.density <= 1e5 and model.density == float(value)


# -- activations --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def beam_sim():
    return Simulator(get_model("beam"))


@FAST
@given(value=numbers)
def test_step_refuses_activations_outside_0_1(value, beam_sim):
    a = np.zeros(beam_sim.m)
    a[2] = value
    if math.isfinite(value) and 0 <= value <= 1:
        beam_sim.check_activation(a)
    else:
        with pytest.raises(ParameterError, match=beam_sim.model.exciter_names[2]):
            beam_sim.step(a)


@pytest.mark.parametrize("value", ["5", "-0.5", "nan", "1.01", "x"])
def test_simulate_activate_out_of_range_is_refused(value, tmp_path, capsys):
    assert main(["simulate", "--steps", "1", "--quiet", "--out", str(tmp_path), "--activate", f"UL_L={value}"]) == 2
    assert "--activate UL_L" in capsys.readouterr().err


def test_reference_returning_nan_is_refused_with_the_time():
    model = get_model("beam")
    task = get_task("protrusion", model)

    class Broken:
        name, duration, nodes = task.name, task.duration, task.nodes

        def position(self, t):
            p = task.position(t)
            return p * np.nan if t > 0.015 else p

    with pytest.raises(ParameterError, match=r"reference at t = 0.02 s"):
        track(Simulator(model), Broken(), steps=3, progress=False, frames=False)


# -- run records ----------------------------------------------------------------------------------
def _copy(run, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(run, d)
    return d


def _manifest(d):
    return d / "checkpoint" / "manifest.json"


def _edit_manifest(d, fn):
    m = json.loads(_manifest(d).read_text())
    fn(m)
    _manifest(d).write_text(json.dumps(m))


EDITS = {
    "truncate part": lambda d: (lambda p: p.write_bytes(p.read_bytes()[:100]))(sorted((d / "checkpoint").glob("part-*"))[0]),
    "garbage manifest": lambda d: _manifest(d).write_text("{not json"),
    "NaN in manifest": lambda d: _manifest(d).write_text(_manifest(d).read_text().replace('"h": 0.01', '"h": NaN')),
    "drop a key": lambda d: _edit_manifest(d, lambda m: m.pop("exciter_names")),
    "change a length": lambda d: _edit_manifest(d, lambda m: m.update(steps=m["steps"] + 1)),
    "wrong type": lambda d: _edit_manifest(d, lambda m: m.update(h="0.01")),
    "delete a part": lambda d: sorted((d / "checkpoint").glob("part-*"))[0].unlink(),
    "extra exciter": lambda d: _edit_manifest(d, lambda m: m["exciter_names"].append("X")),
    "empty manifest": lambda d: _manifest(d).write_bytes(b""),
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_edited_record_is_refused_as_damaged(edit, beam_run, tmp_path, capsys):
    d = _copy(beam_run, tmp_path)
    EDITS[edit](d)
    with pytest.raises(RunRecordError, match="damaged run record"):
        RunRecord.load(d)
    assert main(["replay", str(d), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "damaged run record" in err and "Traceback" not in err


def _rewrite_part(d, **changes):
    """Change arrays of the first part and re-hash it in the manifest (a consistent but wrong record)."""
    from hydrostat.output.provenance import file_hash

    part = sorted((d / "checkpoint").glob("part-*"))[0]
    with np.load(part) as z:
        arrays = {k: z[k] for k in z.files}
    for k, fn in changes.items():
        arrays[k] = fn(arrays[k])
    np.savez(part, **arrays)
    _edit_manifest(d, lambda m: m["parts"][0].update(sha256=file_hash(part)))


@pytest.mark.parametrize("change", ["activation 1.5", "activation -0.5", "one position fewer", "NaN position",
                                    "NaN constraint impulse"])
def test_consistent_but_wrong_record_is_refused(change, beam_run, tmp_path, capsys):
    d = _copy(beam_run, tmp_path)
    fn = {"activation 1.5": {"activations": lambda a: a + 1.5},
          "activation -0.5": {"activations": lambda a: a - 0.5},
          "one position fewer": {"positions": lambda p: p[:-1]},
          "NaN position": {"positions": lambda p: p * np.nan},
          "NaN constraint impulse": {"continuation_constraint_impulse": lambda a: a * np.nan}}[change]
    _rewrite_part(d, **fn)
    assert main(["replay", str(d), "--quiet"]) == 2
    assert "damaged run record" in capsys.readouterr().err


def test_old_single_file_record_is_validated(beam_run, tmp_path):
    d = _copy(beam_run, tmp_path)
    shutil.rmtree(d / "checkpoint")
    assert RunRecord.load(d).n_steps == 4  # trajectory.npz alone still reads
    (d / "trajectory.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(RunRecordError, match="not a readable .npz"):
        RunRecord.load(d)


def test_checkpoints_write_only_new_steps(tmp_path):
    model = get_model("beam")
    task = get_task("protrusion", model)
    out = tmp_path / "run"
    track(Simulator(model), task, out=out, steps=25, progress=False, frames=False, checkpoint_every=10,
          settings=ControllerSettings(w_a=1e-5))
    parts = sorted(p.name for p in (out / "checkpoint").glob("part-*.npz"))
    assert parts == ["part-000000-000010.npz", "part-000010-000020.npz", "part-000020-000025.npz"]
    m = json.loads(_manifest(out).read_text())
    assert set(m["outputs"]) == {"activations.csv", "tracking.csv", "summary.json", "trajectory.npz"}


def test_summary_is_strict_json():
    from hydrostat.output.io import strict_json

    with pytest.raises(HydrostatError, match=r"x\.y\[1\]"):
        strict_json({"x": {"y": [1.0, float("nan")]}})


# -- resume and replay compatibility ---------------------------------------------------------------------
@pytest.mark.parametrize("change,shown", [(["--wa", "0.5"], "controller.w_a"), (["--h", "0.02"], "step.h"),
                                          (["--feedback", "off"], "controller.feedback_time"),
                                          (["--solver", "daqp"], "controller.solver")])
def test_resume_refuses_a_different_setting(change, shown, beam_run, tmp_path, capsys):
    d = _copy(beam_run, tmp_path)
    rc = main(["track", "protrusion", "--model", "beam", "--steps", "6", "--quiet", "--no-figures", "--no-frames",
               "--out", str(d), "--resume"] + change)
    err = capsys.readouterr().err
    assert rc == 2 and shown in err and "cannot resume" in err


def test_resume_takes_a_record_without_continuation_and_refuses_one_that_does_not_fit(beam_run, tmp_path, capsys):
    """A record made before the continuation was saved resumes from its state alone; a continuation of the
    wrong size (another model's) is refused, naming the entry."""
    resume = ["track", "protrusion", "--model", "beam", "--steps", "6", "--quiet", "--no-figures", "--no-frames",
              "--resume", "--out"]
    assert set(RunRecord.load(beam_run).continuation) == {"constraint_impulse", "constraint_shifts"}
    old = _copy(beam_run, tmp_path / "old")
    from hydrostat.output.provenance import file_hash

    part = sorted((old / "checkpoint").glob("part-*"))[0]
    with np.load(part) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("continuation_")}
    np.savez(part, **arrays)
    _edit_manifest(old, lambda m: m["parts"][0].update(sha256=file_hash(part)))
    assert RunRecord.load(old).continuation == {}
    assert main(resume + [str(old)]) in (0, 1) and RunRecord.load(old).n_steps == 6
    wrong = _copy(beam_run, tmp_path / "wrong")
    _rewrite_part(wrong, continuation_constraint_impulse=lambda a: a[:-1])
    assert main(resume + [str(wrong)]) == 2
    err = capsys.readouterr().err
    assert "cannot resume: the saved constraint_impulse has shape" in err and "Traceback" not in err
    assert "--override" in err
    assert main(resume + [str(wrong), "--override"]) in (0, 1)  # from the state alone, and the log says so
    r = RunRecord.load(wrong)
    assert r.n_steps == 6 and any("without the saved continuation" in line for line in r.log)


def test_resume_override_records_the_change(beam_run, tmp_path, capsys):
    d = _copy(beam_run, tmp_path)
    assert main(["track", "protrusion", "--model", "beam", "--steps", "6", "--quiet", "--no-figures", "--no-frames",
                 "--out", str(d), "--resume", "--override", "--wa", "0.5"]) in (0, 1)
    r = RunRecord.load(d)
    assert r.n_steps == 6 and r.settings["controller"]["w_a"] == 0.5
    assert r.settings["overrides"][0]["at_step"] == 4 and "controller.w_a" in r.settings["overrides"][0]["changes"]


def test_resume_compares_settings_generically(beam_run, tmp_path):
    """A key added later (e.g. horizon settings) is compared without code naming it."""
    model = get_model("beam")
    task = get_task("protrusion", model)
    d = _copy(beam_run, tmp_path)
    stored = RunRecord.load(d).settings
    meta = {"model_spec": "beam", "horizon": {"N": 5}}
    with pytest.raises(HydrostatError, match=r'horizon: run "\(absent\)", now \{"N": 5\}'):
        track(Simulator(model), task, out=d, steps=6, progress=False, frames=False, resume=True, meta=meta,
              settings=ControllerSettings(**{k: (tuple(v) if k == "fallbacks" else v)
                                             for k, v in stored["controller"].items()}))


def test_replay_refuses_a_different_model(beam_run, tmp_path, capsys):
    d = _copy(beam_run, tmp_path)
    _edit_manifest(d, lambda m: m["settings"]["provenance"].update(model_hash="0" * 64))
    assert main(["replay", str(d), "--quiet"]) == 2
    assert "model content hash differs" in capsys.readouterr().err


@pytest.mark.artisynth
def test_artisynth_path_gives_the_tasks_and_is_recorded(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("HYDROSTAT_ARTISYNTH_DIR")
    out = tmp_path / "run"
    assert main(["track", "protrusion", "--model", f"artisynth:{data_dir}", "--steps", "1", "--quiet",
                 "--no-figures", "--no-frames", "--out", str(out)]) in (0, 1)
    p = json.loads((out / "summary.json").read_text())["settings"]["provenance"]
    assert p["model_spec"] == f"artisynth:{data_dir.resolve()}" and "tongue.elem" in p["model_files"]
    assert list(p["task_files"]) == ["tasks/protrude_final.txt"]
    copy = tmp_path / "data"
    shutil.copytree(data_dir, copy)
    (copy / "tongue.node").write_text((copy / "tongue.node").read_text() + "\n")  # same mesh, other file
    assert main(["replay", str(out), "--model", f"artisynth:{copy}", "--quiet"]) == 2
    assert "tongue.node" in capsys.readouterr().err


def test_beam_task_does_not_depend_on_the_environment(monkeypatch, tmp_path):
    m = get_model("beam")
    monkeypatch.delenv("HYDROSTAT_ARTISYNTH_DIR", raising=False)
    a = get_task("protrusion", m).keyframes
    monkeypatch.setenv("HYDROSTAT_ARTISYNTH_DIR", str(tmp_path))
    np.testing.assert_array_equal(get_task("protrusion", m).keyframes, a)


def test_model_that_takes_no_argument_refuses_one(capsys):
    assert main(["show", "beam:/no/such/path"]) == 2
    assert "takes no argument" in capsys.readouterr().err


# -- files and interrupts ------------------------------------------------------------------------------
def test_out_naming_a_file_is_refused_before_computing(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["track", "protrusion", "--model", "beam", "--steps", "1", "--quiet", "--out", str(f)]) == 2
    assert "existing file" in capsys.readouterr().err


def test_show_vtu_directory(tmp_path, capsys):
    assert main(["show", "beam", "--vtu", str(tmp_path)]) == 0
    assert (tmp_path / "beam.vtu").is_file()


def test_ctrl_c_says_what_is_saved_and_how_to_resume(tmp_path, monkeypatch, capsys):
    from hydrostat.control import controller

    real = controller.TrackingController.step
    calls = {"n": 0}

    def step(self, k=None):
        calls["n"] += 1
        if calls["n"] > 12:
            raise KeyboardInterrupt
        return real(self, k)

    monkeypatch.setattr(controller.TrackingController, "step", step)
    out = tmp_path / "run"
    rc = main(["track", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--no-frames", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 130 and "Traceback" not in err
    assert "12 step(s) saved" in err and f"--out {out} --resume" in err
    assert RunRecord.load(out).n_steps == 12


@FAST
@given(option=st.sampled_from(["--horizon", "--horizon-stride"]), value=junk)
def test_cli_horizon_options_are_accepted_meaningfully_or_refused(option, value, tmp_path_factory, capsys):
    """N and the stride are integers ≥ 1 with stride ≤ N; anything else is refused naming the option."""
    out = tmp_path_factory.mktemp("fuzz_horizon")
    text = "nan" if isinstance(value, float) and math.isnan(value) else str(value)
    argv = ["track", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--no-frames", "--out", str(out),
            "--steps", "1", f"{option}={text}"] + (["--horizon", "4"] if option == "--horizon-stride" else [])
    try:
        number = float(text)
    except ValueError:
        number = float("nan")
    ok = math.isfinite(number) and number.is_integer() and 1 <= number <= (4 if option == "--horizon-stride" else 1e7) \
        and text.strip().lstrip("+-").isdigit()
    rc, cap = _run(argv, capsys)
    assert "Traceback" not in cap.err
    if not ok:
        assert rc == 2 and option in cap.err, (argv, rc, cap.err)
        return
    assert rc == 0, cap.err
    method = json.loads((out / "summary.json").read_text())["settings"]["method"]
    key = "n_stages" if option == "--horizon" else "stride"
    assert method["method"] == "horizon" and method[key] == int(number)


def test_export_refuses_a_name_that_is_not_a_model_file(tmp_path, capsys):
    """The mesh is written beside the model as .vtu: `export beam beam.vtu` would overwrite the model with it."""
    for name in ("beam.vtu", "model.txt"):
        assert main(["export", "beam", str(tmp_path / name)]) == 2
        assert "ending in .toml" in capsys.readouterr().err
        assert not (tmp_path / name).exists()


def test_show_refuses_a_figure_format_before_building_the_model(tmp_path, capsys):
    assert main(["show", "beam", "--png", str(tmp_path / "x.xyz")]) == 2
    err = capsys.readouterr()
    assert "--png" in err.err and ".png" in err.err and "exciters" not in err.out


def test_simulate_without_activate_on_a_model_other_than_the_beam_says_what_to_pass(tmp_path, capsys):
    assert main(["simulate", "--model", "tongue", "--steps", "1", "--quiet", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--activate not given" in err and "the beam's" in err and "GGA" in err


def test_optimise_records_the_whole_model_spec(data_dir, tmp_path, monkeypatch):
    """The ArtiSynth data path (and a refinement) are part of the spec a replay rebuilds the model from."""
    import hydrostat.output.optimise as optimise_module

    seen = {}

    def stop(*args, meta, **kwargs):
        seen.update(meta)
        raise HydrostatError("stopped before optimising")

    monkeypatch.setattr(optimise_module, "optimise", stop)
    spec = f"artisynth:{data_dir}"
    assert main(["optimise", "protrusion", "--model", spec, "--steps", "2", "--quiet", "--out", str(tmp_path / "o")]) == 2
    assert seen["model_spec"].startswith(f"artisynth:{data_dir.resolve()}")  # (recorded resolved: a link followed)


def test_show_refuses_an_exciter_set_on_a_model_with_one(capsys):
    assert main(["show", "beam", "--exciters", "unilateral"]) == 2
    assert "has one exciter set" in capsys.readouterr().err
