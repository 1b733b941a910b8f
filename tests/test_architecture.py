"""Issue 25: the package's layers, read from its own source.

Imports inside functions count as much as those at the top: a cycle hidden in
a function still ties the modules together.
"""

import ast
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1] / "src" / "napari_grain3d"
PKG = "napari_grain3d"
MAX_LINES = 80


def modules():
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = list(p.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def imports(mods):
    """(importer, imported module, names, the importer's package) for every
    import of the package's own modules."""
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[:len(pkg.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] != PKG:
                    continue
                names = [a.name for a in node.names]
                sub = [f"{target}.{n}" for n in names if f"{target}.{n}" in mods]
                rest = [n for n in names if f"{target}.{n}" not in mods]
                if rest or not sub:     # "from . import mod" imports mod, not the package
                    yield m, target, rest, pkg
                for s in sub:
                    yield m, s, [], pkg
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == PKG:
                        yield m, a.name, [], pkg


def folder(mod, mods):
    p = mods[mod]
    return p.parent


def test_the_import_graph_has_no_cycle():
    mods = modules()
    g = nx.DiGraph()
    for m, target, _, _ in imports(mods):
        if target in mods and target != m:
            g.add_edge(m, target)
    cycles = [sorted(c) for c in nx.strongly_connected_components(g) if len(c) > 1]
    assert cycles == []


def test_no_private_name_crosses_a_package_folder():
    mods = modules()
    crossing = []
    for m, target, names, _ in imports(mods):
        if target not in mods or folder(m, mods) == folder(target, mods):
            continue
        private_module = any(part.startswith("_") and part != "__init__"
                             for part in target.split(".")[1:])
        bad = [n for n in names if n.startswith("_")]
        # a package's own private modules are its business (core.reconstruct._driver
        # is reached through core.reconstruct); another folder may not reach in
        if bad or (private_module and not target.startswith(m.rsplit(".", 1)[0] + ".")):
            crossing.append((m, target, bad))
    assert crossing == []


def test_core_functions_are_short_enough_to_hold_in_the_head():
    """No function of core/ (its docstring included) is longer than MAX_LINES,
    except the numba loops of kernels.py."""
    core = ROOT / "core"
    too_long = {}
    for p in core.rglob("*.py"):
        if p.name == "kernels.py":          # the numba loops
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES:
                    too_long[f"{p.relative_to(core).as_posix()}:{node.name}"] = n
    assert too_long == {}
