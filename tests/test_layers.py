"""The package's layers: which subpackage may import which, checked over every import in the source.

Stages run in one direction, assets/hand -> (contact) -> record -> render -> label -> loaders -> model, and every stage
reads and writes the store, the hub. A stage may import the base (errors, conventions, sim), the store and
earlier stages, never a later one. The tools over all stages (view, recipe, the `contactart` CLI and the
package root that re-exports the loaders) may import anything; nothing but a tool may import a tool.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "contactart_data"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

# The package root (`contactart_data/__init__.py`) is its own layer: it re-exports the loaders, so importing
# it from below the loaders hides an upward edge.
TOP = "__init__"
_BASE = frozenset({"errors", "conventions", "_version"})
_UNDER_STAGES = _BASE | {"sim", "store", "scale"}
_ANY = frozenset({"*"})

# layer -> the layers it may import besides itself ("*": any). A layer missing here fails the test, so a new
# subpackage has to be placed.
ALLOWED: dict[str, frozenset[str]] = {
    # base: shared facts, errors and the version string, no stage
    "_version": frozenset(),
    "errors": frozenset(),
    "conventions": frozenset({"errors"}),
    # process-wide SAPIEN handles (one renderer per process): infrastructure under the simulating stages
    "sim": _BASE,
    # the hub every stage reads and writes; it knows formats, not stages
    "store": _BASE,
    # Ray tasks writing into icechunk forks (issue 17): infrastructure under the stages, over the store
    "scale": _BASE | {"store"},
    # stages, in order
    "assets": _BASE,
    "hand": _BASE,
    # contact geometry over assets and hand (surface samples, hand-mesh distance, physics agreement): shared by
    # record's QA gate and the label stage, so one implementation decides both
    "contact": _BASE | {"assets", "hand"},
    "record": _UNDER_STAGES | {"assets", "hand", "contact"},
    "render": _UNDER_STAGES | {"assets", "hand", "contact", "record"},
    "label": _UNDER_STAGES | {"assets", "hand", "contact", "record", "render"},
    "loaders": _UNDER_STAGES | {"assets", "hand", "contact", "record", "render", "label"},
    # the model package (issue 14): loaders, hand, conventions and errors only; it never opens the store itself
    "model": _BASE | {"hand", "loaders"},
    # export/import to other tools' formats (issue 18): reads the store, rebuilds scenes from assets and hand
    "interop": _UNDER_STAGES | {"assets", "hand", "record", "render", "label"},
    # tools over all stages
    "view": _ANY,
    "recipe": _ANY,
    "cli": _ANY,
    TOP: _ANY,
}


def layer_of(module: str) -> str:
    """The layer of a dotted module name inside the package: its first component under the root, or TOP."""
    parts = module.split(".")
    assert parts[0] == PACKAGE, module
    return parts[1] if len(parts) > 1 else TOP


def _resolve_from(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module a `from X import ...` reads from, relative imports resolved."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _import_module_target(node: ast.Call) -> str | None:
    """The module a literal `importlib.import_module(...)` names (an f-string counts by its literal head)."""
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
    if name != "import_module" or not node.args:
        return None
    arg = node.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        return str(arg.values[0].value).rstrip(".")
    return None


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """Every package module `source` imports, anywhere (module level, functions, TYPE_CHECKING blocks).

    Returns (line, dotted module) pairs; `from contactart_data import x` names `contactart_data.x` when x is a
    layer, else the package root (it then reads a name the root defines or re-exports).
    """
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve_from(module, is_package, node)
            if target == PACKAGE:
                for alias in node.names:
                    name = f"{PACKAGE}.{alias.name}" if alias.name in ALLOWED else PACKAGE
                    found.append((node.lineno, name))
            else:
                found.append((node.lineno, target))
        elif isinstance(node, ast.Call) and (target := _import_module_target(node)):
            found.append((node.lineno, target))
    return sorted((line, m) for line, m in found if m == PACKAGE or m.startswith(PACKAGE + "."))


def violations(source: str, module: str, where: str, is_package: bool = False) -> list[str]:
    """One line per import of `source` (module `module`, shown as `where`) that the ALLOWED table forbids."""
    src = layer_of(module)
    if src not in ALLOWED:
        return [f"{where}: layer {src!r} is not in the ALLOWED table of tests/test_layers.py"]
    allowed = ALLOWED[src]
    bad = []
    for line, target in imported_modules(source, module, is_package):
        dst = layer_of(target)
        if dst == src or "*" in allowed or dst in allowed:
            continue
        what = "the package root (it re-exports the loaders)" if dst == TOP else dst
        rule = ", ".join(sorted(allowed))
        bad.append(f"{where}:{line} -> {target}: {src} may not import {what} (allowed: {rule})")
    return bad


def _package_modules() -> list[tuple[Path, str, bool]]:
    """(file, dotted module name, is a package __init__) for every .py file in the package."""
    out = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts = parts[:-1]
        out.append((path, ".".join(parts), is_package))
    return out


def test_every_import_follows_the_layers():
    """No module imports a layer its row of ALLOWED leaves out."""
    modules = _package_modules()
    assert len(modules) > 20, f"found only {len(modules)} modules under {ROOT}"
    bad = []
    for path, module, is_package in modules:
        where = str(path.relative_to(ROOT.parent))
        bad += violations(path.read_text(), module, where, is_package)
    assert not bad, f"{len(bad)} imports break the layers:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    ("source", "module", "expected"),
    [
        # a function-level import of a later stage
        ("import os\n\ndef f():\n    from contactart_data.render import stage\n",
         "contactart_data.store.fake",
         ["x.py:4 -> contactart_data.render: store may not import render"]),
        # a relative import climbing out of the stage
        ("from ..label.contact import x\n", "contactart_data.render.fake",
         ["x.py:1 -> contactart_data.label.contact: render may not import label"]),
        # `from contactart_data import <layer>` and the package root
        ("from contactart_data import record, __version__\n", "contactart_data.hand.fake",
         ["x.py:1 -> contactart_data: hand may not import the package root (it re-exports the loaders)",
          "x.py:1 -> contactart_data.record: hand may not import record"]),
        # a literal importlib.import_module
        ("import importlib\nimportlib.import_module('contactart_data.loaders.index')\n",
         "contactart_data.conventions.fake",
         ["x.py:2 -> contactart_data.loaders.index: conventions may not import loaders"]),
    ],
)
def test_checker_catches_planted_violations(source, module, expected):
    """The checker finds upward edges in every import form; the message names file, line and edge."""
    found = violations(source, module, "x.py")
    assert [f.split(" (allowed")[0] for f in found] == expected


def test_checker_allows_the_legal_edges():
    """Earlier stages, the store, the base and the layer itself pass; an unknown layer is reported."""
    source = (
        "from contactart_data.store import Dataset\nfrom contactart_data.assets.meta import CATEGORIES\n"
        "from contactart_data.sim import shared_renderer\nfrom . import scene\nfrom .stereo import x\n"
        "import numpy\n"
    )
    assert violations(source, "contactart_data.render.fake", "x.py") == []
    assert violations("", "contactart_data.newstage.fake", "x.py") == [
        "x.py: layer 'newstage' is not in the ALLOWED table of tests/test_layers.py"
    ]
