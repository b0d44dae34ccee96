"""The package's layers are the ones docs/design.md draws: every import of every module,
function-level ones included, goes to its own floor or one below."""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "python" / "perceptcore"


def floors() -> list[list[str]]:
    """The layer table's floors, highest first: each the entries of one line of the code block
    under "## Layers" (``dir/``, ``module.py`` or ``_core``); indented lines continue a floor."""
    text = (REPO / "docs" / "design.md").read_text()
    block = text.split("## Layers", 1)[1].split("```", 2)[1]
    result = []
    for line in block.strip("\n").splitlines():
        if line[:1].isspace():
            continue
        entries = re.split(r"\s{2,}", line.strip(), maxsplit=1)[0]
        result.append([entry.strip() for entry in entries.split(",")])
    return result


def module_name(path: Path) -> str:
    parts = ["perceptcore", *path.relative_to(PACKAGE).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def floor_of(module: str, table: list[list[str]]) -> int:
    """The floor (0 the highest) of ``module`` (``perceptcore.x.y``)."""
    parts = module.split(".")[1:]
    candidates = ["__init__.py"] if not parts else [f"{parts[0]}/", f"{parts[0]}.py", parts[0]]
    for level, entries in enumerate(table):
        if any(c in entries for c in candidates):
            return level
    raise AssertionError(f"{module} is on no floor of docs/design.md's layer table")


def imports(path: Path, source: str | None = None) -> set[str]:
    """The package's modules that ``path`` (or ``source`` as its text) imports, at any depth
    of its code."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text() if source is None else source)):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
            found |= {f"{target}.{a.name}" for a in node.names} if not node.module else {target}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("perceptcore"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("perceptcore")}
    return found


def resolve(target: str, modules: set[str]) -> str:
    """The module an import names: itself, or the package or module that holds the name."""
    while target not in modules and target.count(".") > 1:
        target = target.rsplit(".", 1)[0]
    return target


def test_the_layer_table_names_every_floor_once_and_every_module():
    table = floors()
    entries = [e for floor in table for e in floor]
    assert len(entries) == len(set(entries)), entries
    for path in PACKAGE.rglob("*.py"):
        floor_of(module_name(path), table)


def test_no_module_imports_from_a_floor_above_its_own():
    table = floors()
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(p) for p in paths} | {"perceptcore._core"}
    upward = []
    for path in paths:
        source = module_name(path)
        for target in imports(path):
            target = resolve(target, modules)
            if target != source and floor_of(target, table) < floor_of(source, table):
                upward.append(f"{source} imports {target}")
    assert not upward, "\n".join(upward)


def test_the_check_sees_a_function_level_import_from_above():
    """An import inside a function counts like one at the top: a filter that imported the
    track command there would be caught."""
    filters = PACKAGE / "tracking" / "filters.py"
    found = imports(filters, "def f():\n    from ..commands.track import track\n    return track\n")
    assert found == {"perceptcore.commands.track"}
    table = floors()
    assert floor_of("perceptcore.commands.track", table) < floor_of(module_name(filters), table)
