r"""A synthetic 3-sensor EMA recording on the built-in tongue, from known activations.

Electromagnetic articulography glues a few sensors to the tongue — here tip,
blade and dorsum on the mid-sagittal line, 1.5 mm under the surface — and
records their positions at a few hundred hertz. This script makes such a
recording whose generating activations are known, so that tracking it can
be checked against them (``tests/problems/test_ema_example.py``):

1. **Generating activations.** A "ta-ka" gesture: the tip and blade rise
   (alveolar closure, keyframe at 0.2 s), back to rest (0.4 s), then the
   dorsum rises (velar closure, 0.6 s), back to rest (0.8 s); displacements
   :data:`GESTURES`, cubic Hermite keyframes with zero slopes
   (:class:`problems.tasks.Task`). The local tracking controller with its
   default settings tracks these marker targets; its activations a_k
   (k = 0 … K−1, each held over [kh, (k+1)h), h = 10 ms) are the known
   generating activations, written to ``ema_activations.csv`` (columns
   ``time`` = kh in s and one per exciter, in [0, 1]). The achieved sensor
   paths, not the targets, are what is recorded: the tip rises 6.9 mm, the
   dorsum 4.6 mm.
2. **Forward replay.** The activations are replayed open loop (no
   controller) with half the step, h/2 = 5 ms, each a_k held over two half
   steps, and the sensors' positions p_i = Σ_a N_a(ξ_i) x_a at every half step
   are the noise-free recording at 200 Hz (``ema_clean.csv``). The finer
   step makes the "measurement" a slightly different discretisation from
   the one tracking it, as a real recording would be.
3. **Noise.** Independent Gaussian noise of σ = :data:`NOISE_SIGMA` (0.2 mm,
   of the order of EMA's sensor noise) on every coordinate, seeded
   (:data:`SEED`), gives ``ema.csv`` (millimetres, header ``tip.x [mm]``, …).
   ``ema.toml`` is its task file: the tip and blade by rest position, the
   dorsum by element and natural coordinates, and ``smoothing = "auto"``
   (a smoothing spline with λ by generalised cross-validation) so that the
   noise is not differentiated into the velocity targets.

Why these activations are identifiable: three sensors give 9 velocity rows
for 11 exciters, so H_m (9 × 11) has a null space of dimension ≥ 2; a and
a + n with H_m n = 0 move the sensors alike, and only the component of a in
the row space of H_m can be recovered from the recording. With the bounds
inactive, the controller's L2-regularised choice

    a = H_mᵀ (H_m H_mᵀ + (w_a/w_m) I)⁻¹ v̄

lies in that row space for any w_a > 0. So activations made by the
controller on the same three sensors are recoverable: tracking the path they
produced (H_m a) with a weaker regulariser, w_a' ≪ w_a, gives
H_mᵀ (H_m H_mᵀ + (w_a'/w_m) I)⁻¹ H_m a → a as w_a'/w_a → 0, the projection of
a onto the row space, i.e. a itself. Tracking with the same w_a would shrink
them once more (the ridge of the achieved velocities is smaller again) and
lag the path by about σ; the recovery therefore uses :data:`RECOVERY_W_A` =
w_a / 10 (``hydrostat track --task ema.toml --wa 0.03``). Hand-made ramps of
a few muscles would in general not lie in the row space, and their recovery
would fail for reasons that have nothing to do with the tracker. The two
gestures use different muscles at different times, so the per-muscle rank
correlation over time tests the timing, not only one rise and fall.

Run ``python -m problems.examples.make_ema [OUT_DIR]`` (default: this
folder); it rebuilds the four files (to their printed digits; about 1.5 min on
the default tongue).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: file names of the example, in its folder
TASK_FILE, CSV_FILE, CLEAN_FILE, ACTIVATION_FILE = "ema.toml", "ema.csv", "ema_clean.csv", "ema_activations.csv"
#: standard deviation of the measurement noise on every coordinate, m
NOISE_SIGMA = 0.2e-3
#: seed of the noise generator
SEED = 20120821
#: regulariser weight w_a that tracks the recording back (module doc: a tenth of the generating default 0.3)
RECOVERY_W_A = 0.03
#: sampling rate of the recording, Hz (the replay step is 1 / RATE = h / 2)
RATE = 200.0
#: the model and exciter set the recording is made on
MODEL, EXCITERS = "tongue", "bilateral"
#: length of the recording, s
DURATION = 0.8
#: sensors: name → (i, depth): it sits between rays i and i + 1 of the tongue's surface fan (ray 0 is the apex),
#: ``depth`` m under the surface
SENSORS = {"tip": (1, 1.5e-3), "blade": (4, 1.5e-3), "dorsum": (7, 1.5e-3)}
#: keyframe times, s, and each sensor's displacement from rest there, m (x posterior, z up)
KEY_TIMES = (0.0, 0.2, 0.4, 0.6, 0.8)
GESTURES = {
    "tip": ((0, 0, 0), (-2.0e-3, 0, 10.0e-3), (0, 0, 0), (1.0e-3, 0, -2.0e-3), (0, 0, 0)),
    "blade": ((0, 0, 0), (0, 0, 6.0e-3), (0, 0, 0), (1.0e-3, 0, 2.0e-3), (0, 0, 0)),
    "dorsum": ((0, 0, 0), (0, 0, 1.0e-3), (0, 0, 0), (2.0e-3, 0, 8.0e-3), (0, 0, 0)),
}
#: the marker given by element and natural coordinates in the task file (the others by rest position)
BY_ELEMENT = "dorsum"


def sensor_positions(model) -> dict[str, np.ndarray]:
    """Rest position of each sensor (m, rounded to 1 µm): mid-sagittal, between two rays of the
    surface fan, ``depth`` along the line to the layer below."""
    from problems.tongue import DEFAULT_RESOLUTION, TongueGrid

    grid = TongueGrid(*DEFAULT_RESOLUTION)
    X = model.mesh.nodes
    out = {}
    for name, (i, depth) in SENSORS.items():
        top = 0.5 * (X[grid.node(i, grid.mid, grid.nz)] + X[grid.node(i + 1, grid.mid, grid.nz)])
        below = 0.5 * (X[grid.node(i, grid.mid, grid.nz - 1)] + X[grid.node(i + 1, grid.mid, grid.nz - 1)])
        d = (below - top) / np.linalg.norm(below - top)
        out[name] = np.round(top + depth * d, 6)
    return out


def marker_tables(model) -> list[dict]:
    """The task file's [[marker]] tables (mm; the dorsum by element and natural coordinates)."""
    from hydrostat.data.markers import locate

    tables = []
    for name, p in sensor_positions(model).items():
        if name == BY_ELEMENT:
            mk = locate(model.mesh, p, name)
            tables.append({"name": name, "element": mk.element, "xi": [round(v, 6) for v in mk.xi]})
        else:
            tables.append({"name": name, "position": [round(v * 1e3, 3) for v in p]})
    return tables


def generating_activations(model, targets, rest: np.ndarray) -> np.ndarray:
    """Step 1 of the module doc: the local controller's activations (K, m) tracking the gestures."""
    from hydrostat.control.controller import ControllerSettings, TrackingController
    from hydrostat.fe.step import Simulator
    from problems.tasks import Task

    keys = rest[None] + np.array([GESTURES[n] for n in SENSORS]).transpose(1, 0, 2)
    gesture = Task("ta-ka", EXCITERS, np.array(KEY_TIMES), keys, DURATION, np.arange(len(SENSORS)))
    sim = Simulator(model)
    ctl = TrackingController(sim, targets, lambda t: gesture.position(t).ravel(), settings=ControllerSettings())
    n_steps = int(round(DURATION / sim.settings.h))
    return np.array([ctl.step(k).a for k in range(n_steps)])


def replay_markers(model, targets, A: np.ndarray) -> np.ndarray:
    """Step 2: sensor positions (2K + 1, n, 3) of the open-loop replay at half steps."""
    from hydrostat.fe.step import Simulator

    sim = Simulator(model)
    sim = sim.with_settings(h=sim.settings.h / 2)  # each a_k held over two half steps
    out = [targets.measure(sim.state.x)]
    for a in A:
        for _ in range(2):
            out.append(targets.measure(sim.step(a).x))
    return np.array(out).reshape(len(out), -1, 3)


def _write_csv(path: Path, header: list[str], times: np.ndarray, values: np.ndarray, digits: int) -> None:
    """``time`` (s, 3 decimals) and ``values`` (len(times), …) with ``digits`` decimals."""
    lines = [",".join(["time"] + header)]
    lines += [",".join([f"{t:.3f}"] + [f"{v:.{digits}f}" for v in row])
              for t, row in zip(times, values.reshape(len(times), -1))]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def task_toml(tables: list[dict]) -> str:
    """The task file (:mod:`hydrostat.data.taskfile`) of the noisy recording with these [[marker]] tables."""
    from hydrostat.data.modelfile import _toml

    head = {"name": "ema-ta-ka", "model": MODEL, "exciters": EXCITERS, "trajectories": CSV_FILE, "unit": "mm",
            "smoothing": "auto"}
    lines = [f"# Synthetic EMA recording made by make_ema.py (noise σ = {NOISE_SIGMA * 1e3:g} mm, seed {SEED})"]
    lines += [f"{k} = {_toml(v)}" for k, v in head.items()]
    for t in tables:
        lines.append("\n[[marker]]")
        lines += [f"{k} = {_toml(v)}" for k, v in t.items()]
    return "\n".join(lines) + "\n"


def make(out: Path = HERE) -> dict[str, Path]:
    """Write the example's four files into ``out`` (module doc); returns them by role."""
    from hydrostat.control.targets import Targets
    from hydrostat.data.markers import Marker, locate
    from problems import get_model

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = get_model(MODEL, exciters=EXCITERS)
    tables = marker_tables(model)
    markers = [Marker(t["name"], t["element"], tuple(t["xi"])) if "element" in t
               else locate(model.mesh, np.asarray(t["position"]) * 1e-3, t["name"]) for t in tables]
    names = [m.name for m in markers]
    support = model.mesh.elements[[m.element for m in markers]]
    coef = np.array([m.weights() for m in markers])
    targets = Targets.of_points(model.mesh.n_nodes + np.arange(len(markers)), support, coef, "xyz", names)
    rest = targets.measure(model.mesh.nodes).reshape(-1, 3)
    A = generating_activations(model, targets, rest)
    P = replay_markers(model, targets, A)
    times = np.arange(len(P)) / RATE
    noisy = P + np.random.default_rng(SEED).normal(0.0, NOISE_SIGMA, P.shape)
    files = {"task": out / TASK_FILE, "csv": out / CSV_FILE, "clean": out / CLEAN_FILE,
             "activations": out / ACTIVATION_FILE}
    files["task"].write_text(task_toml(tables), encoding="utf-8")
    columns = [f"{n}.{c} [mm]" for n in names for c in "xyz"]
    _write_csv(files["csv"], columns, times, noisy * 1e3, 4)
    _write_csv(files["clean"], columns, times, P * 1e3, 4)
    _write_csv(files["activations"], list(model.exciter_names), times[:-1:2], A, 6)
    return files


if __name__ == "__main__":
    for role, path in make(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE).items():
        print(f"{role}: {path}")
