"""Model summary (hydrostat/summary.py): counts equal direct computation."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hydrostat.fe.assembly import Discretisation
from hydrostat.output.summary import base_group_name, model_summary, summary_markdown
from problems.artisynth import load_artisynth
from problems.beam import beam


def test_beam_summary_counts():
    m = beam()
    s = model_summary(m)
    json.dumps(s)  # plain values only
    X = m.mesh.nodes
    assert s["nodes"] == len(X) == 13 * 5 * 5
    assert s["elements"] == 12 * 4 * 4
    fixed = np.flatnonzero(X[:, 0] < 1e-12)
    assert s["fixed_nodes"] == len(fixed) == 25
    assert s["dof"] == 3 * (len(X) - len(fixed))
    assert s["constraints"] == s["elements"]  # hard incompressibility: one per hex
    d = Discretisation(m, jit=False)  # the counts the solver uses
    assert (s["dof"], s["constraints"]) == (d.n, d.n_constraints)
    assert s["segments"] == d.n_segments == len(m.muscles.segments(m.mesh))
    assert s["volume"] == pytest.approx(0.06 * 0.02 * 0.02, rel=1e-12)
    g = {row["name"]: row for row in s["groups"]}
    for grp in m.muscles.groups:
        assert g[grp.name]["fascicles"] == len(grp.fascicles)
        assert g[grp.name]["segments"] == sum(len(f) - 1 for f in grp.fascicles)
        assert g[grp.name]["max_force"] == grp.max_force
    assert g["UL_L"]["fascicles"] == 4 and g["UL_L"]["segments"] == 4 * 12  # 2×2 lines along 12 hexes
    assert g["TRANS"]["segments"] == 12 * 5 * 4  # x > 0 stations × z lines × y segments
    assert s["fascicles"] == sum(len(grp.fascicles) for grp in m.muscles.groups)
    assert s["max_force"] == pytest.approx(4 * 0.5 / 2 + 0.5 + 2 * 0.5 / 2)  # UL/LL × 4, TRANS, VERT × 2
    assert s["exciters"] == m.exciter_names


def test_markdown_table():
    md = summary_markdown(beam())
    assert "| degrees of freedom | 900 |" in md
    assert "| UL_L | 4 | 48 | – | 0.25 |" in md
    assert md.count("\n| ") >= 10 and "**total**" in md


def test_base_group_name():
    assert base_group_name("GGP_L") == "GGP" and base_group_name("TRANS_R") == "TRANS"
    assert base_group_name("SL") == "SL" and base_group_name("_L") == "_L"


@pytest.mark.artisynth
def test_artisynth_summary(data_dir):
    s = model_summary(load_artisynth(data_dir))
    assert (s["nodes"], s["elements"], s["dof"], s["fixed_nodes"]) == (948, 740, 2493, 117)
    assert (s["fascicles"], s["segments"]) == (308, 1574)
    assert s["max_force"] == pytest.approx(310.5)
