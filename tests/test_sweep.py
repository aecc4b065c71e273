"""Sweeps on dask: identical to serial, robust to a killed worker, cached by configuration and code version."""
import json
import os
import time

import pytest

pytest.importorskip("dask.distributed")

from hydrostat.errors import HydrostatError  # noqa: E402
from hydrostat.sweep import WORKER_ENV, case_key, connect, local_cluster, run_sweep  # noqa: E402
from problems.cases import build_terms  # noqa: E402

BEAM_CASES = [{"model": "beam", "task": t, "steps": 3, "w_a": w}
              for t in ("protrusion", "upward-bending") for w in (0.1, 1.0)]


@pytest.fixture(scope="module")
def client():
    from dask.distributed import Client

    cluster = local_cluster(2)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def _no_temporaries(path):
    return [p.name for p in (path / "cases").iterdir() if p.name.startswith(".")]


def test_four_beam_cases_on_two_workers_equal_the_serial_run(tmp_path, client):
    serial = run_sweep("problems.cases:tracking_case", BEAM_CASES, tmp_path / "serial", scheduler="serial",
                       progress=False)
    dist = run_sweep("problems.cases:tracking_case", BEAM_CASES, tmp_path / "dask", client=client, progress=False)
    assert [r["status"] for r in dist] == ["ok"] * 4
    # the workers run single-threaded, this process with its kernel and MKL threads: the same cases to
    # rounding (summation order), not necessarily to the last bit
    for a, b in zip(serial, dist):
        assert a["key"] == b["key"] and a["result"].keys() == b["result"].keys()
        for k, v in a["result"].items():
            _assert_close(b["result"][k], v, k)
    env = client.run(lambda: {k: os.environ.get(k) for k in WORKER_ENV})
    assert len(env) == 2 and all(e == WORKER_ENV for e in env.values())
    assert all(n == 1 for n in client.nthreads().values())


def _pretend_other_code(version):
    import hydrostat.sweep

    hydrostat.sweep._VERSION.clear()
    if version is not None:
        hydrostat.sweep._VERSION[("hydrostat", "problems")] = version


def test_a_cluster_running_other_code_or_lacking_the_case_function_is_refused(tmp_path, client):
    """Records are filed under this process's code version: a worker that runs other code, or cannot import
    the case function, is refused by name before any case runs (its results would pass as this code's)."""
    with pytest.raises(HydrostatError, match="cannot import the case function 'no_such_module:case'"):
        run_sweep("no_such_module:case", [{"i": 0}], tmp_path, client=client, progress=False)
    client.run(_pretend_other_code, "0123456789abcdef")
    try:
        with pytest.raises(HydrostatError, match=r"worker at tcp://.*runs other hydrostat code \(version 0123"):
            run_sweep("tests.test_sweep:_slow_case", [{"i": 0, "sleep": 0.0}], tmp_path, client=client,
                      progress=False)
    finally:
        client.run(_pretend_other_code, None)
    assert not (tmp_path / "cases").exists()  # nothing ran, nothing was filed


def _assert_close(got, want, where):
    """Numbers to rounding (m, N/m: far below any physics), labels exactly, lists and dicts item by item
    (pytest.approx refuses strings inside containers in recent pytest)."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and got.keys() == want.keys(), where
        for k in want:
            _assert_close(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, (list, tuple)):
        assert isinstance(got, (list, tuple)) and len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            _assert_close(g, w, f"{where}[{i}]")
    elif isinstance(want, (int, float)) and not isinstance(want, bool):
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12), where
    else:
        assert got == want, where


def _slow_case(config):
    time.sleep(config["sleep"])
    if config.get("fail"):
        raise ValueError("this case fails on purpose")
    if config.get("die"):
        os._exit(1)  # the worker process dies inside the case
    calls.append(config["i"])
    return {"x": config["i"] ** 2, "y": float("nan") if config.get("nan") else 0.0}


calls: list[int] = []


def test_a_case_whose_result_cannot_be_written_fails_alone(tmp_path):
    """A NaN in a result (JSON has none) is that case's failure, recorded with where it is; the cases after
    it still run (the record's write refused it and stopped the sweep)."""
    cases = [{"i": i, "sleep": 0.0, "nan": i == 0} for i in range(3)]
    recs = run_sweep(_slow_case, cases, tmp_path, scheduler="serial", progress=False)
    assert [r["status"] for r in recs] == ["failed", "ok", "ok"]
    assert "result.y = nan" in recs[0]["error"]
    assert len(list((tmp_path / "cases").glob("*.json"))) == 3


def test_a_lost_case_is_recorded_and_the_others_finish(tmp_path):
    """A case whose worker keeps dying is recorded as lost (its time unknown: null, not a NaN that the
    record's write refused, which stopped the sweep with nothing after it written)."""
    import dask
    from dask.distributed import Client

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        cluster = local_cluster(1)
        with Client(cluster) as c:
            cases = [{"i": 0, "sleep": 0.0, "die": True}] + [{"i": i, "sleep": 0.0} for i in (1, 2)]
            recs = run_sweep("tests.test_sweep:_slow_case", cases, tmp_path, client=c, progress=False)
        cluster.close()
    # (dask also counts a case queued on the dying worker as failed: it may be lost beside the first)
    assert recs[0]["status"] == "lost" and "ok" in [r["status"] for r in recs[1:]]
    assert all(r["status"] in ("ok", "lost") for r in recs)
    assert len(list((tmp_path / "cases").glob("*.json"))) == 3
    stored = json.loads((tmp_path / "cases" / f"{recs[0]['key']}.json").read_text())
    assert stored["status"] == "lost" and stored["seconds"] is None


def test_a_config_with_a_tuple_is_cached_as_stored(tmp_path):
    """A config compares with its record after the record's own JSON round trip (a tuple is a list there):
    before, it never matched and was computed again at every run."""
    calls.clear()
    cases = [{"i": 3, "sleep": 0.0, "pair": (1, 2)}]
    for _ in range(3):
        recs = run_sweep(_slow_case, cases, tmp_path, scheduler="serial", progress=False, version="v")
    assert calls == [3] and recs[0]["config"]["pair"] == [1, 2]


@pytest.mark.parametrize("kw", [{"scheduler": "serial", "workers": 2}, {"workers": 0}, {"workers": -5},
                                {"workers": 1.5}, {"scheduler": "tcp://127.0.0.1:9", "workers": 2}])
def test_workers_is_refused_where_it_means_nothing_or_is_not_a_count(tmp_path, kw):
    with pytest.raises(HydrostatError, match="workers"):
        run_sweep(_slow_case, [{"i": 1, "sleep": 0.0}], tmp_path, progress=False, **kw)


def test_a_failed_case_is_recorded_and_the_others_finish(tmp_path):
    cases = [{"i": i, "sleep": 0.0, "fail": i == 1} for i in range(3)]
    recs = run_sweep(_slow_case, cases, tmp_path, scheduler="serial", progress=False)
    assert [r["status"] for r in recs] == ["ok", "failed", "ok"]
    assert "on purpose" in recs[1]["error"] and "Traceback" in recs[1]["traceback"]
    assert json.loads((tmp_path / "cases" / f"{recs[1]['key']}.json").read_text())["status"] == "failed"


def test_killing_a_worker_mid_sweep_still_completes_with_nothing_half_written(tmp_path, client):
    import threading

    import signal

    cases = [{"i": i, "sleep": 1.5} for i in range(4)]
    pids = client.run(os.getpid)  # the worker processes this test's cluster started
    victim = sorted(pids.values())[0]
    killed = []

    def kill_one():
        time.sleep(0.8)  # both workers are inside their first case
        os.kill(victim, signal.SIGKILL)
        killed.append(victim)

    threading.Thread(target=kill_one, daemon=True).start()
    recs = run_sweep("tests.test_sweep:_slow_case", cases, tmp_path, client=client, progress=False)
    for r in recs:  # every case either finished (resubmitted by dask) or is reported as lost
        assert r["status"] in ("ok", "lost")
        assert r["status"] == "lost" or r["result"] == {"x": r["config"]["i"] ** 2, "y": 0.0}
    files = list((tmp_path / "cases").glob("*.json"))
    assert len(files) == 4 and all(json.loads(f.read_text())["key"] for f in files)
    assert _no_temporaries(tmp_path) == []
    assert killed == [victim] and victim not in client.run(os.getpid).values()  # the nanny restarted it


def test_cache_reuses_finished_cases_and_recomputes_older_code_versions(tmp_path):
    cases = [{"i": i, "sleep": 0.0} for i in range(2)]
    first = run_sweep(_slow_case, cases, tmp_path, scheduler="serial", progress=False, version="v1")
    again = run_sweep(_slow_case, cases, tmp_path, scheduler="serial", progress=False, version="v1")
    assert [r["seconds"] for r in again] == [r["seconds"] for r in first]  # the cached records
    newer = run_sweep(_slow_case, cases, tmp_path, scheduler="serial", progress=False, version="v2")
    assert all(r["code_version"] == "v2" for r in newer)
    stored = json.loads((tmp_path / "cases" / f"{first[0]['key']}.json").read_text())
    assert stored["code_version"] == "v2"


def test_case_key_depends_on_the_full_configuration():
    a = case_key("m:f", {"x": 1, "y": [1, 2]})
    assert a == case_key("m:f", {"y": [1, 2], "x": 1})
    assert a != case_key("m:f", {"x": 1, "y": [1, 3]}) and a != case_key("m:g", {"x": 1, "y": [1, 2]})


def test_unreachable_scheduler_says_to_drop_the_option():
    with pytest.raises(HydrostatError, match="drop --scheduler") as e:
        connect("tcp://127.0.0.1:9", timeout=1.0)
    assert "127.0.0.1:9" in str(e.value)


def test_unknown_muscle_in_a_lesion_list_names_it():
    with pytest.raises(HydrostatError, match="'XYZ'"):
        build_terms([["Paralysis", {"names": ["GGP", "XYZ"]}]], ["GGP", "GGM"])


def test_a_case_is_pinned_to_its_model_data(tmp_path, monkeypatch):
    """An ArtiSynth case carries its data folder's digest: another folder (or edited files) gives another
    cache key, and a worker reading other data refuses the case by name instead of computing it there."""
    import shutil

    from problems.cases import case_spec, data_digest, pin_data

    src = os.environ.get("HYDROSTAT_ARTISYNTH_DIR")
    if not src:
        pytest.skip("HYDROSTAT_ARTISYNTH_DIR not set: ArtiSynth tongue data absent")
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(src, a)
    shutil.copytree(src, b)
    edited = next(p for p in sorted(b.rglob("*")) if p.is_file())
    edited.write_bytes(edited.read_bytes() + b"\n")
    monkeypatch.setenv("HYDROSTAT_ARTISYNTH_DIR", str(a))
    [pinned] = pin_data([{"model": "artisynth", "task": "protrusion"}])
    assert pinned["data"] == data_digest(f"artisynth:{a}") != data_digest(f"artisynth:{b}")
    assert case_key("m:f", pinned) != case_key("m:f", {**pinned, "data": data_digest(f"artisynth:{b}")})
    assert case_spec(pinned) == f"artisynth:{a}"
    monkeypatch.setenv("HYDROSTAT_ARTISYNTH_DIR", str(b))
    with pytest.raises(HydrostatError, match=r"its data files .* are not the ones the sweep was set up with"):
        case_spec(pinned)
    assert pin_data([{"model": "tongue"}]) == [{"model": "tongue"}]  # a built-in model: the code version covers it


def test_code_version_follows_the_package_data_too(tmp_path, monkeypatch):
    """A task file shipped in a package (problems/examples) is part of what a cached case was computed from."""
    import hydrostat.sweep as sweep

    pkg = tmp_path / "sweep_pkg"
    (pkg / "__pycache__").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "task.csv").write_text("t,x\n0,0\n")
    monkeypatch.syspath_prepend(str(tmp_path))

    def version():
        sweep._VERSION.pop(("sweep_pkg",), None)
        return sweep.code_version(("sweep_pkg",))

    first = version()
    (pkg / "__pycache__" / "x.cpython.pyc").write_bytes(b"bytecode")
    (pkg / ".task.csv.swp").write_bytes(b"an editor's")
    (pkg / "notes.json").write_text("{}")  # not shipped, so not hashed
    assert version() == first  # bytecode and an editor's files are not what a case ran
    (pkg / "task.csv").write_text("t,x\n0,1\n")
    assert version() != first


class _FakeClient:
    def __init__(self, answers):
        self.answers = answers

    def run(self, function, *args, on_error="raise"):
        assert on_error == "return"  # one worker's failure must not stop the check of the others
        return self.answers


def test_the_worker_check_refuses_a_missing_hydrostat_and_passes_over_a_dying_worker():
    from hydrostat.sweep import check_workers, code_version

    ok = {"code_version": code_version(), "error": None}
    with pytest.raises(HydrostatError, match=r"worker at tcp://b:1 cannot run hydrostat's sweep \(ModuleNotFound"):
        check_workers(_FakeClient({"tcp://a:1": ok, "tcp://b:1": ModuleNotFoundError("No module named 'hydrostat'")}),
                      "problems.cases:tracking_case")
    with pytest.warns(RuntimeWarning, match="tcp://b:1 did not answer"):
        check_workers(_FakeClient({"tcp://a:1": ok, "tcp://b:1": OSError("connection reset")}),
                      "problems.cases:tracking_case")


def test_the_code_version_hashes_what_an_installed_package_ships():
    """Every package-data pattern of pyproject.toml is hashed, and nothing else but sources: an installed
    worker and a source tree then agree on the version."""
    import tomllib
    from pathlib import Path

    from hydrostat.sweep import _VERSIONED

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    shipped = {pattern.removeprefix("*") for patterns in project["tool"]["setuptools"]["package-data"].values()
               for pattern in patterns}
    assert set(_VERSIONED) == {".py"} | shipped
