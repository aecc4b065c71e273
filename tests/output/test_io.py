"""hydrostat.output.io: a reader never sees a half-written file, and a value JSON cannot hold is refused."""
import json
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from hydrostat.errors import HydrostatError  # noqa: E402
from hydrostat.output.io import save_figure, write_json  # noqa: E402


def test_save_figure_writes_the_format_of_its_suffix_and_releases_a_pyplot_figure(tmp_path):
    fig = plt.figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    png, svg = save_figure(fig, tmp_path / "a.png", close=False), save_figure(fig, tmp_path / "a.svg")
    assert png.read_bytes().startswith(b"\x89PNG") and b"<svg" in svg.read_bytes()
    assert not plt.fignum_exists(fig.number)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "a.svg"]  # no temporary left behind


def test_a_figure_that_fails_to_render_leaves_the_previous_file(tmp_path):
    from matplotlib.artist import Artist

    class Broken(Artist):
        def draw(self, renderer):
            raise RuntimeError("cannot draw")

    path = tmp_path / "fig.png"
    path.write_bytes(b"previous")
    fig = plt.figure()
    fig.add_artist(Broken())
    with pytest.raises(RuntimeError, match="cannot draw"):
        save_figure(fig, path)
    plt.close(fig)
    assert path.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]


def test_write_json_refuses_a_non_finite_number_by_where_it_is_and_keeps_the_old_file(tmp_path):
    path = tmp_path / "r.json"
    write_json(path, {"ok": 1.0})
    with pytest.raises(HydrostatError, match=r"r\.json\.rows\[0\]\.rms = nan"):
        write_json(path, {"rows": [{"rms": math.nan}]})
    assert json.loads(path.read_text()) == {"ok": 1.0}


def test_progress_goes_to_a_partial_file_until_the_run_completes(tmp_path):
    from hydrostat.output.io import partial_path, write_progress

    path = tmp_path / "bench.json"
    write_json(path, {"cases": ["old", "complete"]})
    assert write_progress(path, {"cases": [1]}, complete=False) == partial_path(path) == tmp_path / "bench.partial.json"
    assert json.loads(partial_path(path).read_text()) == {"cases": [1], "complete": False}
    assert json.loads(path.read_text()) == {"cases": ["old", "complete"]}
    write_progress(path, {"cases": [1, 2]}, complete=True)
    assert json.loads(path.read_text()) == {"cases": [1, 2], "complete": True} and not partial_path(path).exists()
