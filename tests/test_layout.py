"""The package layout: public names from the top level, the old flat module paths still importable."""
import importlib
import warnings

import pytest

import hydrostat


@pytest.mark.parametrize("name", sorted(hydrostat._PUBLIC))
def test_public_name_is_the_defining_modules_object(name):
    module = importlib.import_module(hydrostat._PUBLIC[name])
    assert getattr(hydrostat, name) is getattr(module, name)


@pytest.mark.parametrize("old", sorted(hydrostat._MOVED))
def test_old_module_path_is_the_new_module_with_a_deprecation_warning(old):
    import sys

    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=hydrostat._MOVED[old].replace(".", r"\.")):
        module = importlib.import_module(old)
    assert module is importlib.import_module(hydrostat._MOVED[old])


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Simulater'"):
        hydrostat.Simulater  # noqa: B018


def test_every_library_module_sits_in_a_subpackage():
    from pathlib import Path

    top = sorted(p.stem for p in Path(hydrostat.__file__).parent.glob("*.py"))
    assert top == ["__init__", "cli", "errors", "sweep", "validate"], top
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for sub in ("fe", "control", "output"):
            importlib.import_module(f"hydrostat.{sub}")


def test_results_stay_under_25_mb():
    """results/ holds small committed outputs only (the project's rule: under 25 MB in all); a study whose
    figures or animations would take it over writes them smaller, or to out/."""
    from pathlib import Path

    files = [p for p in (Path(__file__).resolve().parents[1] / "results").rglob("*") if p.is_file()]
    sizes = sorted(((p.stat().st_size, p) for p in files), reverse=True)
    total = sum(s for s, _ in sizes)
    largest = ", ".join(f"{p.name} {s / 1e6:.2f} MB" for s, p in sizes[:5])
    assert total < 25e6, f"results/ holds {total / 1e6:.1f} MB (limit 25 MB); the largest: {largest}"
