"""studies/horizon.py refuses a warm start it does not know before any case runs."""
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "studies" / "horizon.py"


@pytest.mark.parametrize("start", ["bestt", "0", "-3", "N5"])
def test_unknown_trajectory_warm_start_is_refused_by_name(start, tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), "--trajectory-warm-start", start, "--runs", str(tmp_path),
                          "--results", str(tmp_path / "results")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert "--trajectory-warm-start" in res.stderr and repr(start) in res.stderr
    assert not (tmp_path / "results").exists()
