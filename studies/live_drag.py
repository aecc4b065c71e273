r"""A target dragged in real time: does the tongue tip follow a user's hand? (issue 10, "real time").

One tip node (the paper's tip node nearest the centroid of the 14) is the only target, tracked in x, y and
z (k = 3, so the controller takes the adjoint response), with the 22 unilateral exciters, which can move
the tip in any direction, and the lagged step matrix; the regulariser's weight w_a is the default's × 3/42,
so that effort weighs against the one point's 3 rows as the default does against the paper's 42
(``problems.tasks.one_point_controller_defaults``). Its target is a :class:`~hydrostat.control.live.MovableTargets`
that the drag moves along a circle in the sagittal (x–z) plane (``problems.tasks.drag_path``): radius
``--radius`` mm, centred ``--radius`` mm above the tip's rest position, forward and up first, once round in
``--period`` s starting at the rest position, then held there for a quarter period.

Two ways the target moves, each run twice: with the position feedback alone (a moved target has no known
velocity) and with the target's velocity estimated from the moves over the last ``--velocity-window`` ms of
simulated time (:meth:`~hydrostat.control.live.MovableTargets.velocity`, given to the controller as ṗ*):

- **paced** (:class:`~hydrostat.control.live.PacedRun`): a second thread moves the target at 60 Hz by the
  wall clock, as a mouse handler would, while the controller steps in time with the wall clock. On a
  machine whose step takes longer than h the simulation falls behind the hand, and the hand's circle takes
  fewer simulated seconds: this is what a user meets here. Its numbers depend on the machine and its load.
  Its velocity is estimated per simulated second (the moves stamped with the simulated time they reach):
  when the simulation runs slower than the wall clock, it sees the hand move that much faster.
- **scheduled**: the target moves by the simulated time (on every step, same path), as on a machine fast
  enough for real time: how well the controller follows the drag itself, reproducible.

Reported: the paced runs' step times (median, 95th percentile, slowest, share slower than h, the largest
lateness, wall over simulated time; the first step left out), and for every run the tip's RMS and largest
distance from the hand (where the hand is as each step ends) and how far the tip trails it: the shift of
whole steps (negative when the tip leads) at which the tip's path best matches the hand's (least squares), in steps and in the hand's
time (the paced run's steps last wall / simulated × h of it).

Writes results/live_drag/live_drag.json and live_drag.png. Usage:
python studies/live_drag.py [--artisynth PATH] [--model artisynth|tongue] [--radius 5] [--period 2]
                            [--velocity-window 100] [--wa W]
python studies/live_drag.py --model tongue --radius 2 --speed-table   (speed_table.json: the estimate against
                                                                      the circle's period, clean and mouse moves)
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

from hydrostat.control.live import PacedRun, pacing_summary
from hydrostat.fe.step import StepSettings
from hydrostat.output.io import save_figure, write_json
from hydrostat.output.provenance import machine
from problems import chosen_model, study_parser
from problems.tasks import DRAG_TASK, drag_controller, drag_path, drag_setup, one_point_controller_defaults

OUT = Path(__file__).resolve().parents[1] / "results" / "live_drag"
INPUT_HZ = 60.0


def delay(hand: np.ndarray, actual: np.ndarray, most: int) -> int:
    """The shift d (−``most`` ≤ d ≤ ``most`` steps) minimising the mean of |actual[k + d] − hand[k]|² over
    the steps both paths have: by how many steps the tip's path trails the hand's (negative: leads it)."""
    n = len(hand)

    def cost(d: int) -> float:
        a, b = (actual[d:], hand[:n - d]) if d >= 0 else (actual[:n + d], hand[-d:])
        return float(np.mean(np.sum((a - b) ** 2, axis=1)))

    shifts = range(-most, most + 1)
    return min(shifts, key=lambda d: (cost(d), abs(d)))


def _lag(seconds: float) -> str:
    return f"trails by {seconds * 1e3:.0f} ms" if seconds >= 0 else f"leads by {-seconds * 1e3:.0f} ms"


def run_scheduled(model, node, path, steps, bar, window: float | None = None, w_a: float | None = None,
                  mouse_hz: float | None = None, pixel_m: float = 0.0) -> dict:
    """The drag by the simulated time: after each step the target is put where the hand is as the step
    ends, or, with ``mouse_hz``, where a mouse reporting at that rate last put it (the hand at its last
    event), rounded to a grid of ``pixel_m`` (0: not rounded)."""
    controller, reference = drag_controller(model, node, w_a=w_a, velocity_window=window)
    h = controller.sim.settings.h
    hand = []

    def follow(step):
        hand.append(path(step.t))  # where the hand is as the step ends
        target = hand[-1]
        if mouse_hz is not None:
            target = np.asarray(path(np.floor(step.t * mouse_hz + 1e-9) / mouse_hz))
            if pixel_m:
                target = np.round(target / pixel_m) * pixel_m
        reference.move_point(0, target)  # what the next step tracks
        bar.update()

    log = PacedRun(controller, clock=lambda: 0.0, sleep=lambda s: None).run(steps, on_step=follow)
    controller.sim.wait_for_factorisation()
    out = _tracking(log, np.array(hand))
    out["delay_s"] = out["delay_steps"] * h  # the simulated time is the hand's here
    return out | {"steps": len(log), "response": controller.describe()["target_response"]}


def run_paced(model, node, path, seconds, bar, window: float | None = None, w_a: float | None = None) -> dict:
    controller, reference = drag_controller(model, node, w_a=w_a, velocity_window=window)
    h = controller.sim.settings.h
    run = PacedRun(controller)
    run.run(1)  # the one-off analysis before the hand starts
    stop = threading.Event()
    start = time.perf_counter()

    def hand():  # a mouse handler: moves by the wall clock, whatever the simulation does
        while not stop.is_set():
            reference.move_point(0, path(time.perf_counter() - start))
            stop.wait(1.0 / INPUT_HZ)

    mover = threading.Thread(target=hand, daemon=True)
    mover.start()
    at_end = []

    def until_done(step):
        at_end.append(reference(0.0))  # where the hand is as the step ends
        bar.update()
        return len(at_end) < 3 or time.perf_counter() - start < seconds  # (at least 3: a summary needs 2)

    try:
        log = run.run(int(10 * seconds / h), on_step=until_done)
    finally:
        stop.set()
        mover.join()
        controller.sim.wait_for_factorisation()
    out = _tracking(log, np.array(at_end)) | pacing_summary(log, h)
    # a step of simulated time lasted wall / simulated × h of the hand's time
    out["delay_s"] = out["delay_steps"] * out["wall_over_simulated"] * h
    return out | {"moves": reference.moves, "wall_s": time.perf_counter() - start}


#: the speed table's circle periods (s), velocity windows (s; None: feedback only) and mouse (Hz, pixel m)
SPEED_PERIODS = (0.1, 0.3, 0.6, 1.0, 2.0)
SPEED_WINDOWS = (None, 0.1, 0.05)
MOUSE = (INPUT_HZ, 1e-4)


def speed_table(model, node, forward, radius, periods=SPEED_PERIODS, windows=SPEED_WINDOWS, bar=None) -> list[dict]:
    """Scheduled drags round circles of each period, with each velocity window, the target moved two ways:
    at every step to where the hand is (``clean``), and as a 60 Hz mouse on a 0.1 mm pixel grid
    (``mouse``): where the velocity estimate helps, where it hurts, and what a real input's coarser moves
    change. One row per period and input: the RMS distance from the hand (m) and the delay (steps) per
    window."""
    bar = bar if bar is not None else _NoBar()
    h = StepSettings().h
    rows = []
    for period in periods:
        path = drag_path(model.mesh.nodes[node], radius, period, forward)
        steps = int(np.ceil(1.25 * period / h - 1e-9))
        for label, mouse in (("clean", None), ("mouse", MOUSE)):
            runs = [run_scheduled(model, node, path, steps, bar, w, None, *(mouse or (None, 0.0))) for w in windows]
            rows.append({"period_s": period, "input": label, "tip_speed_m_s": 2 * np.pi * radius / period,
                         "windows_s": list(windows), "rms_error_m": [r["rms_error_m"] for r in runs],
                         "delay_steps": [r["delay_steps"] for r in runs]})
    return rows


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass


def speed_markdown(rows: list[dict]) -> str:
    """The speed table as the README shows it: RMS mm and delay in steps per window."""
    windows = rows[0]["windows_s"]
    names = ["feedback only" if w is None else f"W = {w * 1e3:.0f} ms" for w in windows]
    lines = ["| T (tip speed) | input | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(windows)]
    for r in rows:
        cells = [f"{e * 1e3:.2f} mm, {d}" for e, d in zip(r["rms_error_m"], r["delay_steps"])]
        lines.append(f"| {r['period_s']:g} s ({r['tip_speed_m_s'] * 1e3:.0f} mm/s) | {r['input']} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def _tracking(log, hand: np.ndarray) -> dict:
    """The tip against the hand at each step's end: RMS and largest distance, and the delay in steps."""
    actual = np.array([s.actual for s in log])
    d = np.linalg.norm(actual - hand, axis=1)
    return {"rms_error_m": float(np.sqrt(np.mean(d ** 2))), "max_error_m": float(d.max()),
            "delay_steps": delay(hand, actual, most=min(50, len(log) // 2)),
            "_hand": hand, "_actual": actual, "_target": np.array([s.target for s in log]),
            "_compute_ms": np.array([s.compute_ms for s in log]),
            "_t": np.array([s.t for s in log])}


RUNS = (("scheduled", "scheduled", False), ("scheduled_velocity", "scheduled", True),
        ("paced", "paced", False), ("paced_velocity", "paced", True))
"""(key, how the target moves, whether the controller takes the target's estimated velocity)"""


def figure(result: dict, path: Path, rest: np.ndarray, h: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 5.4))
    window = result["velocity_window_s"] * 1e3
    for ax, how in zip(axes[:2], ("scheduled", "paced")):
        T = (result[how]["_hand"] - rest) * 1e3
        ax.plot(T[:, 0], T[:, 2], color="tab:red", lw=1.4, label="target (the hand)")
        for key, colour, label in ((how, "tab:blue", "tip, feedback only"),
                                   (f"{how}_velocity", "tab:green", f"tip, + velocity over {window:.0f} ms")):
            r = result[key]
            A = (r["_actual"] - rest) * 1e3
            ax.plot(A[:, 0], A[:, 2], color=colour, lw=1.1,
                    label=f"{label}: RMS {r['rms_error_m'] * 1e3:.2f} mm, {_lag(r['delay_s'])}")
        ax.plot([0], [0], "ko", ms=4, label="rest")
        ax.set_aspect("equal")
        ax.set_xlabel("x − rest (mm)")
        ax.set_ylabel("z − rest (mm)")
        ax.set_title(f"{how}", fontsize=9)
        ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    ax = axes[2]
    for key, colour in (("paced", "tab:blue"), ("paced_velocity", "tab:green")):
        r = result[key]
        ax.plot(np.arange(len(r["_compute_ms"])), r["_compute_ms"], lw=0.8, color=colour,
                label=f"{key.replace('_', ' + ')}: p95 {r['compute_ms_p95']:.1f} ms")
    r = result["paced"]
    ax.axhline(h * 1e3, color="k", lw=1, ls="--", label=f"time step h = {h * 1e3:.0f} ms (real time)")
    # every step after the first (its kernels' first call) in view: a clipped spike hid the slowest step
    top = max(np.max(result[k]["_compute_ms"][1:], initial=0.0) for k in ("paced", "paced_velocity"))
    ax.set_ylim(0, max(2.5 * h * 1e3, 1.05 * top))
    ax.set_xlabel("step")
    ax.set_ylabel("wall time (ms)")
    ax.set_title(f"paced: {100 * r['late_step_share']:.0f} % of the steps took longer than h; "
                 f"wall / simulated {r['wall_over_simulated']:.2f} and "
                 f"{result['paced_velocity']['wall_over_simulated']:.2f}", fontsize=9)
    ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    fig.suptitle(f"a tip target dragged round a circle on {result['model']} (one point, "
                 f"{result['activations']} activations, {result['response']} response, lagged step matrix)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=90)


def main(argv=None) -> dict:
    """Run the study; returns what it wrote, with each run's per-step arrays (``_hand``, ``_actual``,
    ``_compute_ms``, ``_t``) and the drag's ``path``."""
    from tqdm import tqdm

    from hydrostat.validate import positive, real

    parser = study_parser(__doc__, (DRAG_TASK,))
    parser.add_argument("--radius", type=float, default=5.0, help="the circle's radius, mm")
    parser.add_argument("--period", type=float, default=None, help="seconds once round the circle (default 2)")
    parser.add_argument("--wa", type=float, default=None,
                        help="weight of the L2 regulariser (default: the one-point default, "
                        "problems.tasks.one_point_controller_defaults)")
    parser.add_argument("--velocity-window", type=float, default=None,
                        help="ms of simulated time the target velocity is estimated over (the runs with it; at "
                        "least two steps, 20 ms; default 100)")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--speed-table", action="store_true",
                        help="instead: scheduled drags of circles of period 0.1–2 s with no, a 100 ms and a 50 ms "
                        "velocity window, moved at every step and as a 60 Hz mouse on a 0.1 mm grid; writes "
                        "speed_table.json and prints the table")
    args = parser.parse_args(argv)
    if args.speed_table:
        # the table sets its own periods, windows and regulariser: an option it would ignore is refused
        given = [o for o, value in (("--period", args.period), ("--velocity-window", args.velocity_window),
                                    ("--wa", args.wa)) if value is not None]
        if given:
            parser.error(f"--speed-table sets its own periods, velocity windows and regulariser: drop {given[0]} "
                         "(only --radius and the model apply to it)")
    args.period = 2.0 if args.period is None else args.period
    args.velocity_window = 100.0 if args.velocity_window is None else args.velocity_window
    window = real("--velocity-window", args.velocity_window, "ms of simulated time, at least two steps",
                  minimum=2e3 * StepSettings().h, maximum=10_000.0) * 1e-3
    w_a = None if args.wa is None else real("--wa", args.wa, "weight of the L2 regulariser", minimum=0.0,
                                            maximum=1e12)
    radius = positive("--radius", args.radius, "mm", maximum=30.0) * 1e-3
    period = positive("--period", args.period, "s", maximum=60.0)
    name = chosen_model(parser, args)
    if name == "beam":
        parser.error("--model beam has no tongue tip: choose artisynth or tongue")
    load_start = os.getloadavg()
    model, task, node, forward = drag_setup(name, args.artisynth)
    if args.speed_table:
        with tqdm(desc="speed table", unit="step") as bar:
            rows = speed_table(model, node, forward, radius, bar=bar)
        write_json(args.out / "speed_table.json", {"model": model.name, "radius_m": radius, "mouse_hz": MOUSE[0],
                                                   "pixel_m": MOUSE[1], "rows": rows,
                                                   "machine": machine(load_start)})
        print(speed_markdown(rows))
        return {"speed_table": rows}
    x = model.mesh.nodes
    path = drag_path(x[node], radius, period, forward)
    seconds = 1.25 * period
    h = StepSettings().h
    steps = int(np.ceil(seconds / h - 1e-9))
    result = {"model": model.name, "activations": len(model.exciter_names), "tip_node": node,
              "radius_m": radius, "period_s": period, "input_hz": INPUT_HZ, "h_s": h,
              "w_a": one_point_controller_defaults(model)["w_a"] if w_a is None else w_a, "forward_x_sign": forward,
              "velocity_window_s": window}
    for key, how, with_velocity in RUNS:
        w = window if with_velocity else None
        label = f"{how} drag" + (", velocity" if with_velocity else "") + (" (wall clock)" if how == "paced" else "")
        with tqdm(total=steps if how == "scheduled" else None, desc=label, unit="step") as bar:
            if how == "scheduled":
                result[key] = run_scheduled(model, node, path, steps, bar, w, w_a)
            else:
                result[key] = run_paced(model, node, path, seconds, bar, w, w_a)
    result["scheduled_velocity"].pop("response")
    result["response"] = result["scheduled"].pop("response")
    figure(result, args.out / "live_drag.png", x[node], h)
    public = {k: ({kk: vv for kk, vv in v.items() if not kk.startswith("_")} if isinstance(v, dict) else v)
              for k, v in result.items()}
    write_json(args.out / "live_drag.json", public | {"machine": machine(load_start)})
    for run, _, _ in RUNS:
        r = public[run]
        print(f"{run}: RMS {r['rms_error_m'] * 1e3:.2f} mm, max {r['max_error_m'] * 1e3:.2f} mm, "
              f"{_lag(r['delay_s'])}")
    p = public["paced"]
    print(f"paced: step median {p['compute_ms_median']:.1f} ms, p95 {p['compute_ms_p95']:.1f}, max "
          f"{p['compute_ms_max']:.1f}; {100 * p['late_step_share']:.0f} % slower than h; wall/simulated "
          f"{p['wall_over_simulated']:.2f}")
    return result | {"path": path}


if __name__ == "__main__":
    main()
