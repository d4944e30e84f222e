"""The import rules of ARCHITECTURE.md, checked on the source (ast; nothing is imported or run)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "fourdmesh"

FACES = ("cli", "tui")
PRINTER = ("printer",)


@functools.lru_cache(maxsize=None)
def _tree(path: Path) -> ast.AST:
    """Each file parsed once for all the checks (nothing here modifies a tree)."""
    return ast.parse(path.read_text(encoding="utf-8"))


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield path, parts


def _imports(path: Path, parts: list[str]):
    """(absolute dotted module, imported names) for every import in the file."""
    tree = _tree(path)
    package = parts if path.name == "__init__.py" else parts[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, [a.name for a in node.names]


def _top(parts: list[str]) -> str:
    return parts[1] if len(parts) > 1 else ""


def test_fourdmesh_never_imports_fake_printer():
    bad = [f"{p.relative_to(ROOT)}: {m}" for p, parts in _modules() for m, _ in _imports(p, parts)
           if m.split(".")[0] == "fake_printer"]
    assert not bad, bad


# The G-code knowledge the printer side shares with the pipeline (a file is checked and estimated before it
# is streamed), and the plain files both sides read. Dotted prefixes of fourdmesh modules.
PRINTER_MAY_IMPORT = ("printer", "errors", "fsutil", "profile", "durations", "fabrication.safety",
                      "fabrication.machine", "fabrication.tokens", "fabrication.estimate", "fabrication.planner",
                      "pieces.outputs")


def _within(dotted: str, prefixes) -> bool:
    return any(dotted == p or dotted.startswith(p + ".") for p in prefixes)


def test_the_pipeline_does_not_import_the_printer_or_the_faces_and_the_printer_not_the_pipeline():
    bad = []
    for path, parts in _modules():
        top = _top(parts)
        for mod, _ in _imports(path, parts):
            m = mod.split(".")
            if m[0] != "fourdmesh" or len(m) < 2:
                continue
            target = ".".join(m[1:])
            if top in FACES or parts[1:] in (["demo"], ["__main__"]):
                continue  # the faces (and the demo, a face of its own) call both halves
            if top in PRINTER:
                if not _within(target, PRINTER_MAY_IMPORT):
                    bad.append(f"{path.relative_to(ROOT)} imports {mod}")
            elif m[1] in FACES + PRINTER:
                bad.append(f"{path.relative_to(ROOT)} imports {mod}")
    assert not bad, "\n".join(bad)


def test_every_package_is_listed_in_pyproject():
    """setuptools is given an explicit list: a package left off it is missing from a wheel."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in PKG.rglob("__init__.py")}
    assert found - listed == set(), f"packages missing from pyproject.toml: {sorted(found - listed)}"


def test_no_module_imports_another_modules_private_names():
    bad = []
    for path, parts in _modules():
        for mod, names in _imports(path, parts):
            if not mod.startswith("fourdmesh"):
                continue
            for name in names:
                if name.startswith("_") and not name.startswith("__"):
                    bad.append(f"{path.relative_to(ROOT)}: from {mod} import {name}")
    assert not bad, "\n".join(bad)


@functools.lru_cache(maxsize=None)
def _known_modules() -> frozenset[str]:
    return frozenset(".".join(p) for _, p in _modules())


def _module_aliases(tree: ast.AST, parts: list[str], path: Path) -> dict[str, str]:
    """Local name -> fourdmesh module, for ``import fourdmesh.x as y`` and ``from fourdmesh import x``."""
    known = _known_modules()
    package = parts if path.name == "__init__.py" else parts[:-1]
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("fourdmesh") and a.asname:
                    out[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom):
            base = (".".join(package[: len(package) - (node.level - 1)] + ([node.module] if node.module else []))
                    if node.level else node.module or "")
            for a in node.names:
                if f"{base}.{a.name}" in known:
                    out[a.asname or a.name] = f"{base}.{a.name}"
    return out


def test_no_module_reaches_into_another_modules_private_names():
    """``from fourdmesh import calibrate as cal; cal._open_for_update(...)`` is the same breach as importing it."""
    bad = []
    for path, parts in _modules():
        tree = _tree(path)
        aliases = _module_aliases(tree, parts, path)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    assert not bad, "\n".join(bad)


def test_no_module_keeps_state_in_module_globals():
    """No memo decorators, no `global` rebinding, no module-level empty dict/list/set (a cache's start)."""
    bad = []
    for path, parts in _modules():
        tree = _tree(path)
        rel = str(path.relative_to(ROOT))
        for node in ast.walk(tree):
            if isinstance(node, ast.Global):
                bad.append(f"{rel}:{node.lineno}: global {', '.join(node.names)}")
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for d in node.decorator_list:
                    name = ast.unparse(d.func if isinstance(d, ast.Call) else d)
                    if name.split(".")[-1] in ("lru_cache", "cache"):
                        bad.append(f"{rel}:{node.lineno}: @{name} on {node.name}")
        for node in tree.body:
            value = node.value if isinstance(node, (ast.Assign, ast.AnnAssign)) else None
            empty = (isinstance(value, (ast.Dict, ast.List, ast.Set)) and not getattr(value, "keys", None)
                     and not getattr(value, "elts", None)) or (
                isinstance(value, ast.Call) and ast.unparse(value.func) in ("dict", "list", "set", "OrderedDict",
                                                                            "defaultdict", "deque")
                and not value.args)
            if empty:
                bad.append(f"{rel}:{node.lineno}: {ast.unparse(node).split('=')[0].strip()} starts empty at module level")
    assert not bad, "\n".join(bad)



def test_only_the_faces_print_or_read_the_keyboard():
    bad = []
    for path, parts in _modules():
        rel = str(path.relative_to(ROOT))
        if _top(parts) in FACES or parts[1:] in (["demo"], ["__main__"]):
            continue
        tree = _tree(path)
        # Flushing before a C library writes to the file descriptors (cad's OpenCASCADE) is not output.
        flushed = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr == "flush"}
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("print", "input"):
                bad.append(f"{rel}:{node.lineno}: {node.func.id}()")
            elif (isinstance(node, ast.Attribute) and ast.unparse(node) in ("sys.stdout", "sys.stderr", "sys.stdin")
                  and id(node) not in flushed):
                bad.append(f"{rel}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, "\n".join(bad)


def test_simulate_reads_patterns_and_never_writes_gcode():
    allowed = ("errors", "fsutil", "pattern.model", "profile", "defaults", "simulate")
    bad = [f"{p.relative_to(ROOT)} imports {m}" for p, parts in _modules() if _top(parts) == "simulate"
           for m, _ in _imports(p, parts) if m.startswith("fourdmesh.") and not _within(m[len("fourdmesh."):], allowed)]
    assert not bad, "\n".join(bad)
