"""Every public name has a docstring: the API page (`make docs`, pdoc) is made of them."""

import dataclasses
import inspect
from pathlib import Path

import pytest

import spffo_jax.data as data
from spffo_jax import spffo
from spffo_jax.data import Demonstrations


def _own_doc(obj) -> str | None:
    """The docstring written for `obj`, not one Python made up (a NamedTuple's or dataclass's
    "Name(field, ...)", or one inherited from a base class)."""
    if isinstance(obj, property):
        return obj.__doc__
    doc = obj.__dict__.get("__doc__") if isinstance(obj, type) else getattr(obj, "__doc__", None)
    if not doc or (isinstance(obj, type) and doc.startswith(f"{obj.__name__}(")):
        return None
    return doc


def _public(module):
    """The module's exported functions and classes (constants carry `#:` comments instead)."""
    for name in module.__all__:
        obj = getattr(module, name)
        if inspect.isclass(obj) or callable(obj):
            yield f"{module.__name__}.{name}", obj


def _demonstrations_members():
    fields = {f.name for f in dataclasses.fields(Demonstrations)}
    for name, member in vars(Demonstrations).items():
        if name.startswith("_") or name in fields:
            continue
        yield f"Demonstrations.{name}", member.__func__ if isinstance(member, classmethod) else member


PUBLIC = [*_public(spffo), *_public(data), *_demonstrations_members()]


def test_the_names_the_api_page_needs_are_public():
    names = {name for name, _ in PUBLIC}
    for name in ("fit", "Config", "segment", "posterior", "make_policy", "load_model", "log_likelihood"):
        assert f"spffo_jax.spffo.{name}" in names
    for name in ("load", "save", "create", "from_minari", "from_hdf5", "to_minari", "to_hdf5", "subset", "windows"):
        assert f"Demonstrations.{name}" in names


@pytest.mark.parametrize("name,obj", PUBLIC, ids=[name for name, _ in PUBLIC])
def test_public_name_has_a_docstring(name, obj):
    assert _own_doc(obj), f"{name} has no docstring"


def test_make_docs_builds_one_small_page(tmp_path):
    """What `make docs` runs: one page that names the public API, small enough to read."""
    import re
    import subprocess
    import sys

    pytest.importorskip("pdoc")
    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    (command,) = re.findall(r"^docs:.*\n\t\$\(PY\) (-m pdoc .*)$", makefile, flags=re.M)
    args = command.replace("docs/api", str(tmp_path)).split()
    subprocess.run([sys.executable, *args], check=True, capture_output=True)
    page = tmp_path / "spffo_jax" / "spffo.html"
    assert page.stat().st_size < 300_000
    text = page.read_text()
    for name in ("fit", "Config", "segment", "posterior", "make_policy", "load_model", "Demonstrations",
                 "from_minari", "to_hdf5", "num_options"):
        assert f'id="{name}"' in text or f'id="Demonstrations.{name}"' in text or f'id="Config.{name}"' in text, name
