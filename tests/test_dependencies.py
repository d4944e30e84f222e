"""Every third-party module that fourdmesh or fake_printer imports is a declared dependency.

CI installs into a fresh virtual environment, so an undeclared import fails there too; this test
names the module and the file at once, on any machine, before a user meets it.
"""

from __future__ import annotations

import ast
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _declared() -> dict[str, set[str]]:
    """Requirement names (normalised) per group: "" for the core, then each extra."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(reqs):
        out = set()
        for r in reqs:
            name = r.split(";")[0]
            for stop in "<>=![ ~":
                name = name.split(stop)[0]
            out.add(name.strip().lower().replace("_", "-"))
        return out

    groups = {"": names(meta["dependencies"])}
    for extra, reqs in meta.get("optional-dependencies", {}).items():
        groups[extra] = names(reqs)
    return groups


def _top_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    mods = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods.add(node.module.split(".")[0])
    return mods


def test_every_imported_package_is_declared():
    groups = _declared()
    declared = set().union(*groups.values())
    dists = packages_distributions()
    ours = {"fourdmesh", "fake_printer"}
    missing = []
    for folder in ("fourdmesh", "fake_printer"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for mod in sorted(_top_level_imports(path) - ours):
                if mod in sys.stdlib_module_names:
                    continue
                owners = {d.lower().replace("_", "-") for d in dists.get(mod, [])}
                if not owners:
                    # Not installed here: only acceptable for an optional extra's module, which the
                    # code must import lazily behind a clear error naming the extra.
                    owners = {mod.lower().replace("_", "-")}
                if not owners & declared:
                    missing.append(f"{path.relative_to(ROOT)}: imports {mod!r} "
                                   f"(distribution {', '.join(sorted(owners))}) which pyproject.toml does not declare")
    assert not missing, "\n".join(missing)


@pytest.mark.parametrize("module", ["networkx", "charset_normalizer"])
def test_trimesh_lazy_dependencies_are_installed(module):
    # trimesh imports these only on the code paths that need them (fix_winding, ASCII STL): a
    # fresh venv without them turned a badly wound mesh into an internal error.
    __import__(module)
