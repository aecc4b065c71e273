"""The synthetic EMA example (problems/examples/make_ema.py): tracking its three sensors recovers the
activations that made it.

The recording was made by the local controller's activations on the built-in
tongue, replayed open loop at 200 Hz, with Gaussian noise σ = 0.2 mm; the
module docstring of :mod:`problems.examples.make_ema` says why such
activations are identifiable and why the recovery tracks with w_a / 10.
Measured (default tongue): Spearman ρ of the active exciters 0.87 (IL) …
0.99 (MH, TRANS); sagittal RMS marker error 0.10 mm against the noise-free
path (σ/2) and 0.21 mm against the noisy samples (≈ √(σ² + 0.1²)).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from hydrostat.control.controller import ControllerSettings
from hydrostat.data.taskfile import read_task, read_trajectories, task_file_info, task_model_spec
from hydrostat.fe.step import Simulator
from hydrostat.output.run import track
from problems import get_model_with_exciters
from problems.examples import make_ema as ema

#: a generating exciter is active when its peak is at least this fraction of the largest peak
ACTIVE = 0.1
#: the issue's bound on the rank correlation over time of each active exciter
MIN_RANK_CORRELATION = 0.8
#: the sagittal coordinates (x, z) of the markers' rows (y is 0 in every path: the gestures are symmetric)
SAGITTAL = np.array([c != "y" for _ in ema.SENSORS for c in "xyz"])


def _activations(path):
    """(names, time (K,), activations (K, m)) of ema_activations.csv."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    names = list(data.dtype.names[1:])
    return names, data["time"], np.column_stack([data[n] for n in names])


@pytest.fixture(scope="module")
def example():
    path = ema.HERE / ema.TASK_FILE
    model = get_model_with_exciters(task_model_spec(path), task_file_info(path)["exciters"])
    task = read_task(path, model)
    names = [m.name for m in task.markers]
    _, clean = read_trajectories(ema.HERE / ema.CLEAN_FILE, names)
    _, noisy = read_trajectories(ema.HERE / ema.CSV_FILE, names)
    record = track(Simulator(model), task, settings=ControllerSettings(w_a=ema.RECOVERY_W_A), progress=False,
                   frames=False)
    return {"model": model, "task": task, "clean": clean, "noisy": noisy, "record": record,
            "generating": _activations(ema.HERE / ema.ACTIVATION_FILE)}


def test_the_example_files_are_small_and_as_documented(example):
    files = [ema.HERE / f for f in (ema.TASK_FILE, ema.CSV_FILE, ema.CLEAN_FILE, ema.ACTIVATION_FILE)]
    assert sum(f.stat().st_size for f in files) < 200_000
    task, clean, noisy = example["task"], example["clean"], example["noisy"]
    assert np.allclose(np.diff(task.times), 1 / ema.RATE, atol=1e-12) and task.duration == pytest.approx(ema.DURATION)
    # the recording starts at the sensors' rest positions (printed to 1e-4 mm)
    assert np.abs(clean[0] - task.rest_positions(example["model"])).max() < 1e-7
    # the noise: sample standard deviation within 4 standard errors (σ/√(2N), N = 1449 values) of σ;
    # the mean within 4 σ/√N of zero
    e = (noisy - clean).ravel()
    se = ema.NOISE_SIGMA / np.sqrt(2 * e.size)
    assert abs(e.std() - ema.NOISE_SIGMA) < 4 * se and abs(e.mean()) < 4 * ema.NOISE_SIGMA / np.sqrt(e.size)
    names, times, A = example["generating"]
    assert names == list(example["model"].exciter_names) and len(A) == example["record"].n_steps
    assert np.allclose(times, 0.01 * np.arange(len(A)), atol=1e-12) and (A >= 0).all() and (A <= 1).all()


def test_tracking_the_markers_recovers_the_generating_pattern(example):
    names, _, A = example["generating"]
    R = np.asarray(example["record"].activations)
    active = np.flatnonzero(A.max(axis=0) >= ACTIVE * A.max())
    assert len(active) >= 4  # both gestures use several muscles
    rho = {names[j]: spearmanr(A[:, j], R[:, j])[0] for j in active}
    assert min(rho.values()) >= MIN_RANK_CORRELATION, rho
    # the idle ones stay small: noise lets the tracker trade along H_m's null space a little (measured: GGM
    # 0.026, idle at 0.009 in the generation, 0.19 of the largest peak), not recruit another set of muscles
    idle = np.setdiff1d(np.arange(len(names)), active)
    assert R[:, idle].max() <= 0.25 * A.max()


def test_the_tracked_markers_follow_the_recording_within_the_noise(example):
    rec, clean, noisy = example["record"], example["clean"], example["noisy"]
    P = np.asarray(rec.actual)[:, SAGITTAL]  # the markers' x and z at the step times (every 2nd sample)
    C = clean[::2].reshape(len(clean[::2]), -1)[:, SAGITTAL]
    Y = noisy[::2].reshape(len(noisy[::2]), -1)[:, SAGITTAL]
    assert P.shape == C.shape
    rms_clean = np.sqrt(np.mean((P - C) ** 2))
    rms_noisy = np.sqrt(np.mean((P - Y) ** 2))
    sigma = ema.NOISE_SIGMA
    assert rms_clean < sigma  # closer to the true path than the measurements are
    assert rms_noisy < 1.25 * sigma  # √(σ² + rms_clean²) ≤ √2 σ; here ≈ 1.06 σ


@pytest.mark.slow
def test_the_script_regenerates_the_example(tmp_path):
    """make_ema.py rebuilds the committed files (numbers to their printed digits: 1e-4 mm, 1e-6)."""
    files = ema.make(tmp_path)
    assert files["task"].read_text() == (ema.HERE / ema.TASK_FILE).read_text()
    for role, tol in (("csv", 2e-4), ("clean", 2e-4), ("activations", 2e-6)):
        new = np.genfromtxt(files[role], delimiter=",", skip_header=1)
        old = np.genfromtxt(ema.HERE / files[role].name, delimiter=",", skip_header=1)
        assert new.shape == old.shape and np.abs(new - old).max() <= tol, role
