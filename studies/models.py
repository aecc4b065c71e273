"""Model sheets: a summary table and a Fig. 1-like picture of each model.

Writes ``results/models/<model>.md`` (counts: nodes, hexes, DOF, constraints,
fixed nodes, per muscle group fascicles, segments and F_max) and
``results/models/<model>.png`` (front, back and mid-sagittal views) for the
beam, the built-in tongue and the ArtiSynth tongue, so that a reader can check
at a glance that a model is what it should be. The ArtiSynth tongue without a
data path is skipped with a message; a model that fails to load (a data path
that is wrong or broken) is reported on stderr, the others are still drawn,
and the exit status is 1.

Usage: python studies/models.py [--artisynth PATH] [--out results/models]
(PATH defaults to $HYDROSTAT_ARTISYNTH_DIR.)
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hydrostat.errors import ModelError
from hydrostat.output.io import write_atomic
from hydrostat.output.plot import save_model_figure
from hydrostat.output.summary import summary_markdown
from problems import get_model
from problems.artisynth import ENV_VAR


def models(artisynth: str | None):
    """(file stem, model factory) of each model to draw."""
    yield "beam", lambda: get_model("beam")
    yield "tongue", lambda: get_model("tongue")
    if artisynth:
        yield "artisynth", lambda: get_model(f"artisynth:{artisynth}")
    else:
        print(f"skip artisynth: no data directory (pass --artisynth PATH or set {ENV_VAR})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--artisynth", default=os.environ.get(ENV_VAR) or None, metavar="PATH",
                   help=f"ArtiSynth tongue3d data directory (default ${ENV_VAR})")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "results" / "models"))
    args = p.parse_args(argv)
    out = Path(args.out)
    failed = []
    for stem, make in models(args.artisynth):
        try:
            model = make()
        except ModelError as e:
            print(f"error: {stem}: {e}", file=sys.stderr)
            failed.append(stem)
            continue
        md = summary_markdown(model)
        write_atomic(out / f"{stem}.md", md.encode())
        save_model_figure(model, out / f"{stem}.png")
        print(f"wrote {out / stem}.md and .png ({model.mesh.n_elements} hexes, {model.n_dof} DOF)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
