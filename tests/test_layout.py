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
