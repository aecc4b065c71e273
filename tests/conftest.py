import os
from pathlib import Path

import numpy as np
import pytest

from hydrostat.fe.mesh import box


@pytest.fixture
def rng():
    return np.random.default_rng(20121212)


def distorted_patch(rng, n=3, size=0.03, amount=0.2):
    """An n×n×n box whose interior nodes are moved randomly (faces stay planar grids)."""
    mesh = box((size, size, size), (n, n, n))
    X = mesh.nodes.copy()
    h = size / n
    interior = ((X > 1e-12) & (X < size - 1e-12)).all(axis=1)
    X[interior] += rng.uniform(-amount * h, amount * h, size=(interior.sum(), 3))
    return type(mesh)(X, mesh.elements)


def beam_tip_centre(model) -> int:
    """The centre node of the beam's tip face (the tip node nearest the beam's axis)."""
    X = model.mesh.nodes
    tip = model.node_sets["tip"]
    return int(tip[np.argmin(np.linalg.norm(X[tip, 1:], axis=1))])


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The ArtiSynth tongue folder from $HYDROSTAT_ARTISYNTH_DIR: tests that use it
    skip when the variable is unset and fail (in their own checks) when it is set
    but the data are missing or broken."""
    env = os.environ.get("HYDROSTAT_ARTISYNTH_DIR", "").strip()
    if not env:
        pytest.skip("HYDROSTAT_ARTISYNTH_DIR not set: ArtiSynth tongue data absent")
    return Path(env)


def load_study(script: str):
    """The module of ``studies/<script>.py`` (the studies are scripts, not a package), loaded once per
    session under the name ``<script>_study`` (registered first: a study's dataclasses look their module up)."""
    import importlib.util
    import sys

    name = f"{script}_study"
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[1] / "studies" / f"{script}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]
