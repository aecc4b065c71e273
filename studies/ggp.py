"""Why the posterior genioglossus (GGP) is little used in protrusion on the ArtiSynth tongue (issue 9 §2).

Measures, on the paper's protrusion task with the bilateral exciters:
- GGP's operating range on the active force–length curve f_L: each segment's stretch r = l / l_opt at every
  step of the L2 run, against the curve's plateau (f_L ≥ 0.9, |r − 1| ≤ 0.158) and limbs, as F_max-weighted
  fractions; the same for the other exciters for comparison;
- the max-force distribution: each exciter's group force (SPEC §1) and Σ of its segments' F_max, as shares;
- the fixed jaw/hyoid/styloid nodes: the share of each exciter's segment force whose end lies on a fixed node
  (that end's pull goes into the fixed support and does no work on the free tongue) and the share of segments
  with both ends fixed (no effect at all);
- the controller: the L2 run as in results/redundancy (MotionTarget + L2(0.3), τ = 0.05 s), then with
  ArtiSynth's defaults one at a time: the chase time τ = h = 0.01 s; its normalised cost (the motion term
  divided by ‖H_m‖_F², i.e. here the L2 and damping terms multiplied by ‖H_m‖_F²; L2 weight 0.1 and damping
  0.1 as its tongue inverse demo sets them, each divided by the number of exciters); both; and both with u₀
  and H_m from the step system without fibre stiffness (as its non-incremental response is computed).

Writes results/redundancy/artisynth/ggp.json. Usage: python studies/ggp.py (HYDROSTAT_ARTISYNTH_DIR set).
"""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from hydrostat.control.controller import ControllerSettings, TrackingController  # noqa: E402
from hydrostat.control.terms import L2, MotionTarget, Term  # noqa: E402
from hydrostat.fe.forcelength import blemker_active, evaluate  # noqa: E402
from hydrostat.fe.step import Simulator  # noqa: E402
from hydrostat.output.io import write_json  # noqa: E402

PLATEAU = 0.9  # f_L ≥ 0.9 ⇔ |r − 1| ≤ √0.025 ≈ 0.158


class NormalisedRegulariser(Term):
    r"""(w/2)·‖H_m‖_F²·Σ_i (a_i − c_i)²: ArtiSynth's L2 (c = 0) or damping (c = a_prev) term under its cost
    normalisation (the motion term divided by ‖H_m‖_F², so relative to ours these terms are multiplied by it).
    Local problem only (H_m is the step's response)."""

    def __init__(self, weight: float, damping: bool = False):
        self.weight, self.damping = float(weight), bool(damping)

    def _objective(self, ctx):
        d = ctx.a - ctx.a_prev if self.damping else ctx.a
        return 0.5 * self.weight * ca.sumsqr(ctx.H_m) * ca.dot(d, d)


class PassiveResponseController(TrackingController):
    """Chooses a from u₀ and H_m of the step system with all fibre stiffness off (ArtiSynth's
    non-incremental ExcitationResponse factorises the step at zero excitations); the step itself is
    taken with the controller's own linearisation (fibre stiffness at a_prev), as before."""

    def _choose(self, ls, a_prev, step_index):
        sim, s0 = self.sim, self.sim.state
        _, _, H_m, v0, v_bar = self.response(sim.linearise(stiffness_activation=np.zeros(sim.m)))
        qp = self.solver.solve(H_m, v_bar, a_prev, step_index, v0=v0, p0=self.targets.measure(s0.x),
                               p_star=self.reference(s0.t + sim.settings.h), t=s0.t)
        x0, H = ls.activation_response()
        return qp, x0 + H @ qp.a, self.J @ (x0 + H @ qp.a)[:sim.disc.n], 0.0


def run(sim, task, terms, feedback_time, controller=TrackingController):
    settings = ControllerSettings(feedback_time=feedback_time)
    ctl = controller.for_task(sim, task, settings=settings, terms=terms)
    X, A, err = [sim.state.x.copy()], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for k in range(int(round(task.duration / sim.settings.h))):
            s = ctl.step(k)
            X.append(sim.state.x.copy())
            A.append(s.a)
            err.append(np.linalg.norm((s.actual - s.target).reshape(-1, 3), axis=1).mean())
    return np.array(X), np.array(A), np.array(err)


def main(argv=None) -> int:
    import argparse

    from problems import get_model_with_exciters, model_spec
    from problems.tasks import get_task

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "results" / "redundancy" / "artisynth" / "ggp.json",
                   help="the JSON to write (default: results/redundancy/artisynth/ggp.json)")
    args = p.parse_args(argv)

    data = os.environ.get("HYDROSTAT_ARTISYNTH_DIR")
    if not data:
        raise SystemExit("set HYDROSTAT_ARTISYNTH_DIR to the ArtiSynth tongue folder")
    model = get_model_with_exciters(model_spec("artisynth", data), "bilateral")
    task = get_task("protrusion", model, data_dir=data)
    names = list(model.exciter_names)
    m = len(names)
    sim = Simulator(model)
    disc = sim.disc
    seg = disc.segments
    E = disc.excitation.tocsc()  # (S, m)
    owner = np.asarray(E.argmax(axis=1)).ravel()  # each segment's exciter (bilateral: one each)
    fmax = seg.max_force
    fixed = (disc.dof[seg.nodes] < 0).any(axis=2)  # (S, 2): end fixed
    out = {"model": model.name, "task": "protrusion", "exciters": names}

    # max-force distribution
    group_force = {g.name: float(g.max_force) for g in model.muscles.groups}
    ex_group = {n: sum(v for g, v in group_force.items() if g == n or g.rsplit("_", 1)[0] == n) for n in names}
    seg_sum = {n: float(fmax[owner == j].sum()) for j, n in enumerate(names)}
    out["max_force"] = {
        "group_force_N": ex_group, "group_share": {n: v / sum(ex_group.values()) for n, v in ex_group.items()},
        "segment_sum_N": seg_sum, "segment_share": {n: v / sum(seg_sum.values()) for n, v in seg_sum.items()},
        "segments": {n: int((owner == j).sum()) for j, n in enumerate(names)}}

    # fixed nodes
    ends = fixed.sum(axis=1)
    out["fixed_nodes"] = {n: {
        "force_share_on_fixed_ends": float((fmax * ends)[owner == j].sum() / (2 * fmax[owner == j].sum())),
        "force_share_both_ends_fixed": float(fmax[(owner == j) & (ends == 2)].sum() / fmax[owner == j].sum()),
        "force_share_one_end_fixed": float(fmax[(owner == j) & (ends == 1)].sum() / fmax[owner == j].sum()),
        "segments_one_end_fixed": int(((owner == j) & (ends == 1)).sum()),
        "segments_both_fixed": int(((owner == j) & (ends == 2)).sum())} for j, n in enumerate(names)}

    # controller variants
    h = sim.settings.h
    base = [MotionTarget(1.0), L2(0.3)]
    artisynth = [MotionTarget(1.0), NormalisedRegulariser(0.1 / m), NormalisedRegulariser(0.1 / m, damping=True)]
    variants = {"L2 0.3, tau 0.05 s (ours)": (base, 0.05), "L2 0.3, tau 0.01 s": (base, h),
                "normalised L2 0.1 + damping 0.1, tau 0.05 s": (artisynth, 0.05),
                "normalised L2 0.1 + damping 0.1, tau 0.01 s (ArtiSynth defaults)": (artisynth, h),
                "ArtiSynth defaults, H from the passive step matrix": (artisynth, h, PassiveResponseController)}
    out["controller"] = {}
    X0 = None
    for label, (terms, tau, *controller) in variants.items():
        sim = Simulator(model)
        X, A, err = run(sim, task, terms, tau, *controller)
        if X0 is None:
            X0 = X
        peak = A.max(axis=0)
        mean = A.mean(axis=0)
        out["controller"][label] = {
            "peak_activation": dict(zip(names, map(float, peak))),
            "mean_activation_share": dict(zip(names, map(float, mean / mean.sum()))),
            "mean_tip_error_m": float(err.mean()), "max_tip_error_m": float(err.max()),
            "GGP_peak": float(peak[names.index("GGP")]), "GGP_rank": int((peak > peak[names.index("GGP")]).sum()) + 1}
        print(label, {n: round(float(100 * p), 1) for n, p in zip(names, peak)}, f"err {1e3 * err.mean():.2f} mm", flush=True)

    # operating range on f_L along the baseline run
    d = X0[:, seg.nodes[:, 1]] - X0[:, seg.nodes[:, 0]]
    r = np.linalg.norm(d, axis=2) / seg.rest_length  # (K+1, S)
    fl = evaluate(blemker_active, r)
    peak_step = int(round(0.5 / h))
    rng = {}
    for j, n in enumerate(names):
        s = owner == j
        w = fmax[s] / fmax[s].sum()
        rs, fs = r[:, s], fl[:, s]
        rng[n] = {"r_min": float(rs.min()), "r_max": float(rs.max()),
                  "r_mean_at_peak": float(w @ rs[peak_step]),
                  "f_L_mean_at_rest": float(w @ fs[0]), "f_L_mean_at_peak": float(w @ fs[peak_step]),
                  "f_L_min_over_run": float((fs @ w).min()),
                  "plateau_share_at_peak": float(w @ (fs[peak_step] >= PLATEAU)),
                  "ascending_limb_share_at_peak": float(w @ ((fs[peak_step] < PLATEAU) & (rs[peak_step] < 1))),
                  "descending_limb_share_at_peak": float(w @ ((fs[peak_step] < PLATEAU) & (rs[peak_step] > 1))),
                  "shortening_share_at_peak": float(w @ (rs[peak_step] < 1))}
    out["force_length"] = {"runs": "the L2 0.3, tau 0.05 s run", "plateau": f"f_L >= {PLATEAU}",
                           "peak_time_s": peak_step * h, "weights": "F_max of the segments", "exciters": rng}
    write_json(args.out, out)
    for n in names:
        x = rng[n]
        fx = out["fixed_nodes"][n]
        print(f"{n:6s} r {x['r_min']:.3f}–{x['r_max']:.3f}, f_L rest {x['f_L_mean_at_rest']:.3f} peak "
              f"{x['f_L_mean_at_peak']:.3f} plateau {100 * x['plateau_share_at_peak']:.0f}% | max force "
              f"{100 * out['max_force']['group_share'][n]:.1f}% / seg {100 * out['max_force']['segment_share'][n]:.1f}%"
              f" | on fixed ends {100 * fx['force_share_on_fixed_ends']:.0f}%, both fixed "
              f"{100 * fx['force_share_both_ends_fixed']:.0f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
