"""The packages keep their layers: the model imports nothing of ours; the drivers and the
protocols import only the model (and themselves); hilctl sits on top of all three."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OURS = {"virtual_env", "drivers", "protocols", "hilctl"}
ALLOWED = {
    "virtual_env": {"virtual_env"},
    "drivers": {"drivers", "virtual_env"},
    "protocols": {"protocols", "virtual_env"},
}


def _our_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {name.split(".")[0] for name in names} & OURS
    return found


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_lower_package_imports_nothing_above_it(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files
    crossings = {str(f.relative_to(ROOT)): sorted(_our_imports(f) - ALLOWED[package])
                 for f in files}
    assert {f: c for f, c in crossings.items() if c} == {}
