"""Reliability of the boundary checks (issue 11): writes results/reliability.md.

Runs a fixed set of hostile inputs per input class through the CLI in-process
(``hydrostat.cli.main``) and the Python API on the beam (and, when
``HYDROSTAT_ARTISYNTH_DIR`` is set, on temporary corrupted copies of the
ArtiSynth data), and tabulates for each class how many cases were tried and
how they ended: refused with a HydrostatError naming the item (exit 2),
accepted with the meaning kept (exit 0), or a failure of the checks (a
traceback, or exit 0 with a bad value) — which must be zero.

    python studies/reliability.py
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hydrostat.cli import main as cli_main  # noqa: E402
from hydrostat.output.io import write_atomic  # noqa: E402
from hydrostat.errors import HydrostatError  # noqa: E402

BAD = ["nan", "inf", "-inf", "-1", "-1e-300", "1e300", "abc", ""]


def cli(argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rc = cli_main(argv)
        except SystemExit as e:  # argparse usage errors
            rc = int(e.code or 0)
        except Exception as e:  # noqa: BLE001 - a traceback is what this study counts
            return -1, f"{type(e).__name__}: {e}"
    return rc, err.getvalue()


def track_argv(out, *extra, steps="1"):
    return ["track", "protrusion", "--model", "beam", "--quiet", "--no-figures", "--no-frames", "--out", str(out),
            "--steps", steps, *extra]


def classify(rc, err, expect_refusal: bool, name: str) -> str:
    if rc == -1 or "Traceback" in err:
        return "traceback"
    if expect_refusal:
        return "refused, named" if rc == 2 and name in err else ("refused, unnamed" if rc == 2 else "ACCEPTED BAD")
    return "accepted" if rc in (0, 1) else "refused"


def main_study() -> list[tuple[str, int, dict]]:
    rows = []
    tmp = Path(tempfile.mkdtemp(prefix="reliability-"))
    try:
        def tally(label, cases):
            counts: dict[str, int] = {}
            for outcome in cases:
                counts[outcome] = counts.get(outcome, 0) + 1
            rows.append((label, sum(counts.values()), counts))

        # CLI numbers
        out = tmp / "cli"
        cases = []
        for opt in ("--wa", "--wm", "--feedback", "--h", "--steps"):
            for v in BAD + ["0"] * (opt in ("--feedback", "--h", "--steps")):
                argv = track_argv(out, f"{opt}={v}") if opt != "--steps" else track_argv(out, steps=v)
                cases.append(classify(*cli(argv), True, opt))
        cases.append(classify(*cli(track_argv(out, "--h=10")), True, "--h"))
        tally("CLI numbers (--wa --wm --feedback --h --steps: NaN, ±inf, negative, tiny, huge, junk, 0)", cases)
        cases = [classify(*cli(["simulate", "--steps", "1", "--quiet", "--out", str(tmp / "sim"), "--activate",
                                f"UL_L={v}"]), True, "--activate") for v in BAD + ["5", "1.01"]]
        tally("CLI activations (--activate UL_L=…)", cases)
        cases = [classify(*cli(track_argv(out, "--feedback=off")), False, "")]
        tally("CLI feedback off (explicit)", cases)

        # API settings
        from hydrostat.control.controller import ControllerSettings
        from hydrostat.fe.model import RayleighDamping
        from hydrostat.fe.step import StepSettings

        cases = []
        for cls, fields in ((ControllerSettings, ("w_m", "w_a", "feedback_time")),
                            (StepSettings, ("h", "max_speed", "volume_tolerance", "constraint_iterations")),
                            (RayleighDamping, ("alpha", "beta"))):
            for f in fields:
                for v in (float("nan"), float("inf"), -float("inf"), -1.0, 1e300, "abc", True, [1.0]):
                    try:
                        cls(**{f: v})
                        cases.append("ACCEPTED BAD")
                    except HydrostatError as e:
                        cases.append("refused, named" if f in str(e) else "refused, unnamed")
                    except Exception:  # noqa: BLE001
                        cases.append("traceback")
        tally("API settings (ControllerSettings, StepSettings, RayleighDamping)", cases)

        # run records
        base = tmp / "run"
        assert cli(track_argv(base, steps="4"))[0] == 0
        man = lambda d: d / "checkpoint" / "manifest.json"  # noqa: E731

        def edit_json(d, fn):
            m = json.loads(man(d).read_text())
            fn(m)
            man(d).write_text(json.dumps(m))

        edits = {
            "truncate part": lambda d: (lambda p: p.write_bytes(p.read_bytes()[:100]))(sorted((d / "checkpoint").glob("part-*"))[0]),
            "garbage manifest": lambda d: man(d).write_text("{garbage"),
            "NaN token": lambda d: man(d).write_text(man(d).read_text().replace('"h": 0.01', '"h": NaN')),
            "drop a key": lambda d: edit_json(d, lambda m: m.pop("target_labels")),
            "change a length": lambda d: edit_json(d, lambda m: m.update(steps=m["steps"] + 3)),
            "wrong type": lambda d: edit_json(d, lambda m: m.update(h="0.01")),
            "delete a part": lambda d: sorted((d / "checkpoint").glob("part-*"))[0].unlink(),
            "empty manifest": lambda d: man(d).write_bytes(b""),
            "model hash changed": lambda d: edit_json(d, lambda m: m["settings"]["provenance"].update(model_hash="0" * 64)),
        }
        cases = []
        for i, fn in enumerate(edits.values()):
            d = tmp / f"edit{i}"
            shutil.copytree(base, d)
            fn(d)
            rc, err = cli(["replay", str(d), "--quiet"])
            cases.append(classify(rc, err, True, "damaged run record" if i < 8 else "hash differs"))
        tally("edited run records, then replay", cases)
        cases = []
        for change in (["--wa", "0.5"], ["--h", "0.02"], ["--feedback", "off"], ["--solver", "daqp"], ["--wm", "2"]):
            d = tmp / f"resume{len(cases)}"
            shutil.copytree(base, d)
            cases.append(classify(*cli(track_argv(d, "--resume", *change, steps="6")), True, "cannot resume"))
        tally("--resume with a different setting", cases)

        cases = [classify(*cli(["show", "beam:/no/such"]), True, "takes no argument"),
                 classify(*cli(track_argv(tmp / "run" / "summary.json")), True, "--out")]
        tally("model spec argument, --out naming a file", cases)

        # model checks on corrupted copies of the real data
        data = os.environ.get("HYDROSTAT_ARTISYNTH_DIR", "").strip()
        if data:
            sys.path.insert(0, str(ROOT / "tests" / "fe"))
            from test_checks import CORRUPTIONS  # the same corruptions the tests make

            cases = []
            for name, (edit, _, _) in CORRUPTIONS.items():
                d = tmp / f"data-{len(cases)}"
                shutil.copytree(data, d)
                edit(d)
                rc, err = cli(["track", "protrusion", "--model", f"artisynth:{d}", "--steps", "1", "--quiet",
                               "--no-figures", "--no-frames", "--out", str(tmp / "a")])
                cases.append(classify(rc, err, True, "hydrostat:"))
            tally("ArtiSynth copies made physically wrong (duplicate element, styloid id, no attachments, "
                  "node moved 0.5 m, forces 1e12 N / 0 N, target 1 m away)", cases)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return rows


def write(rows, path: Path) -> None:
    lines = ["# Boundary checks: hostile inputs and how they end", "",
             "Regenerate with `python studies/reliability.py` (issue 11). *refused, named*: exit 2 with a "
             "HydrostatError naming the parameter or item; *accepted*: the value was meaningful and kept. "
             "*traceback* and *ACCEPTED BAD* must be 0.", "",
             "| input class | cases | outcome |", "|---|---:|---|"]
    for label, n, counts in rows:
        lines.append(f"| {label} | {n} | {', '.join(f'{k}: {v}' for k, v in sorted(counts.items()))} |")
    bad = sum(c.get("traceback", 0) + c.get("ACCEPTED BAD", 0) for _, _, c in rows)
    lines += ["", f"Failures of the checks (tracebacks or bad values accepted): **{bad}**.", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, "\n".join(lines).encode())


def main(argv=None) -> int:
    """Run the hostile cases and write the table (``--out``, default results/reliability.md): 1 when a check
    failed (a traceback or a bad value accepted)."""
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "results" / "reliability.md",
                   help="the Markdown table to write (default: results/reliability.md)")
    args = p.parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    rows = main_study()
    write(rows, args.out)
    print(args.out.read_text())
    return 1 if sum(c.get("traceback", 0) + c.get("ACCEPTED BAD", 0) for _, _, c in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())
