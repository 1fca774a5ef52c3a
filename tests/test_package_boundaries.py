"""The packages keep their layers: the model imports nothing of ours; the drivers and the
protocols import only the model (and themselves); the rest of hilctl sits on top of all three.
All four install under the one name ``hilctl``: the design card's top-level folders
(``virtual_env/``, ``drivers/``, ``protocols/``) are the sources of ``hilctl.virtual_env``,
``hilctl.drivers`` and ``hilctl.protocols``, linked into ``hilctl/``."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LOWER = ("virtual_env", "drivers", "protocols")
#: Modules of the top package that import nothing of ours, so that every layer may use them:
#: how a file the user names is read, and how a refusal echoes a value.
LEAVES = ("hilctl.input_files", "hilctl.echo")
ALLOWED = {
    "virtual_env": {"hilctl.virtual_env", *LEAVES},
    "drivers": {"hilctl.drivers", "hilctl.virtual_env", *LEAVES},
    "protocols": {"hilctl.protocols", "hilctl.virtual_env", *LEAVES},
}


def _imported_modules(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
    return found


def _layer(module: str) -> str | None:
    """The layer an absolute import belongs to: ``hilctl.drivers``, ..., ``hilctl`` for the top,
    the bare name for an import of a top-level folder, None for anything not ours."""
    parts = module.split(".")
    if parts[0] in LOWER:
        return parts[0]
    if parts[0] != "hilctl":
        return None
    if module in LEAVES:
        return module
    if len(parts) > 1 and parts[1] in LOWER:
        return f"hilctl.{parts[1]}"
    return "hilctl"


@pytest.mark.parametrize("leaf", LEAVES)
def test_a_leaf_module_imports_nothing_of_ours_but_leaves(leaf):
    path = ROOT / (leaf.replace(".", "/") + ".py")
    layers = {_layer(m) for m in _imported_modules(path)} - {None}
    assert layers <= set(LEAVES)


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_lower_package_imports_nothing_above_it(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    crossings = {}
    for f in files:
        layers = {_layer(m) for m in _imported_modules(f)} - {None}
        if layers - ALLOWED[package]:
            crossings[str(f.relative_to(ROOT))] = sorted(layers - ALLOWED[package])
    assert crossings == {}


def test_nothing_imports_the_top_level_folders_by_their_bare_names():
    """``import drivers`` would load a second copy of the package beside ``hilctl.drivers``
    (and works only from the repository's root): every import goes through ``hilctl``."""
    files = [f for top in ("hilctl", "tests", "bench", *LOWER) for f in (ROOT / top).rglob("*.py")
             if "vendor" not in f.parts and not f.is_relative_to(ROOT / "hilctl" / "drivers")
             and not f.is_relative_to(ROOT / "hilctl" / "protocols")
             and not f.is_relative_to(ROOT / "hilctl" / "virtual_env")]
    bare = {str(f.relative_to(ROOT)): sorted(m for m in _imported_modules(f)
                                             if m.split(".")[0] in LOWER)
            for f in files}
    assert {f: m for f, m in bare.items() if m} == {}


@pytest.mark.parametrize("name", LOWER)
def test_the_installed_distribution_has_no_generic_top_level_package(name, tmp_path):
    """Outside the source tree only ``hilctl`` is importable: nothing named ``drivers`` or
    ``protocols`` lands in site-packages to clash with another distribution's."""
    probe = (f"import importlib.util, hilctl.{name}; "
             f"print(importlib.util.find_spec({name!r}) is None)")
    result = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True,
                            text=True, check=True)
    assert result.stdout.strip() == "True"
