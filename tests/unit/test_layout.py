"""The shape of the code (ARCHITECTURE.md): which package may import which, and short files.

Read from the source with `ast` (every import, module level or inside a function), so a new
import against the layering fails here, not in a review.
"""

import ast
import functools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 600

# The layers, bottom up (ARCHITECTURE.md, "Who may import whom"): a stage may import the stages of
# the layers below its own; the layer of stereo, calib and calibration_tables sees only core.
LAYERS = [
    ["firmware_link"],
    ["service.core"],
    ["service.stereo", "service.calib", "calibration_tables"],
    ["service.detect"],
    ["service.fusion"],
    ["service.wire"],
    ["service.sim"],
    ["service.io"],
    ["service.daemon"],
]
ALLOWED = {stage: {s for lower in LAYERS[:k] for s in lower} for k, layer in enumerate(LAYERS) for stage in layer}
ALLOWED["firmware_link"] = set()  # a standalone package: nothing of the project
for stage in ("service.stereo", "service.calib", "calibration_tables"):
    ALLOWED[stage] = {"service.core"}
SOURCE_PACKAGES = ("service", "calibration_tables", "firmware_link")
# Each source file is parsed once per process for the tests that read it (`_import_statements`): under
# pytest-xdist the module runs on one worker, so the ~1 s of parsing is done once, not once a worker.
pytestmark = pytest.mark.xdist_group("tests/unit/test_layout.py")


def _unit(module: str) -> str | None:
    """The layering unit of a dotted module name (service.<stage>, or a top-level package)."""
    parts = module.split(".")
    if parts[0] == "service":
        # service/__init__.py and service/__main__.py: the package's entry (like the CLI)
        return ".".join(parts[:2]) if len(parts) > 1 and not parts[1].startswith("__") else "service"
    return parts[0] if parts[0] in SOURCE_PACKAGES else None


def _module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


@functools.cache  # each file parsed once for the tests that read it; only its imports are kept
def _import_statements(path: Path) -> tuple[tuple[ast.Import | ast.ImportFrom, bool], ...]:
    """Every import statement of ``path`` and whether it is under `if TYPE_CHECKING:`."""
    tree = ast.parse(path.read_text(), filename=str(path))
    annotations_only = {
        id(inner)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING"
        for statement in node.body
        for inner in ast.walk(statement)
    }
    return tuple(
        (node, id(node) in annotations_only)
        for node in ast.walk(tree)
        if isinstance(node, (ast.Import, ast.ImportFrom))
    )


def _imports(path: Path) -> set[str]:
    found = set()
    for node, annotations_only in _import_statements(path):
        if annotations_only:  # `if TYPE_CHECKING:` imports are for annotations only
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def _source_files():
    for package in SOURCE_PACKAGES:
        yield from sorted((ROOT / package).rglob("*.py"))


@functools.cache  # read once for the tests that use it
def _edges() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for path in _source_files():
        here = _unit(_module_name(path))
        for imported in _imports(path):
            there = _unit(imported)
            if there and there != here and there != "service":
                edges.setdefault(here, set()).add(there)
    return edges


def test_each_stage_imports_only_the_stages_below_it():
    wrong = []
    for here, targets in sorted(_edges().items()):
        if here.startswith("service.cli") or here == "service":
            continue  # the CLI (and `python -m service`) may import anything
        allowed = ALLOWED.get(here)
        if allowed is None:
            wrong.append(f"{here}: a stage ARCHITECTURE.md does not know (add it to the layering)")
            continue
        wrong += [f"{here} imports {t}" for t in sorted(targets - allowed)]
    assert not wrong, "imports against the layering:\n" + "\n".join(wrong)


def test_nothing_imports_the_cli():
    users = [here for here, targets in _edges().items() if "service.cli" in targets and here not in {"service"}]
    assert not [u for u in users if not u.startswith("service.cli")], users


def test_the_layering_is_a_dag():
    seen, stack = set(), set()

    def visit(unit, path):
        if unit in stack:
            pytest.fail("import cycle: " + " → ".join(path + [unit]))
        if unit in seen:
            return
        stack.add(unit)
        for nxt in sorted(ALLOWED.get(unit, ())):
            visit(nxt, path + [unit])
        stack.discard(unit)
        seen.add(unit)

    for unit in ALLOWED:
        visit(unit, [])


@pytest.mark.parametrize("folder", ["service", "calibration_tables", "firmware_link", "tests", "bench"])
def test_no_source_file_over_600_lines(folder):
    long = [
        f"{p.relative_to(ROOT)}: {n} lines"
        for p in sorted((ROOT / folder).rglob("*.py"))
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    ]
    assert not long, "\n".join(long)


def test_service_top_level_holds_at_most_8_modules():
    modules = sorted(p.name for p in (ROOT / "service").glob("*.py"))
    assert len(modules) <= 8, modules


def test_numba_kernels_live_in_kernel_files():
    offenders = [
        str(p.relative_to(ROOT))
        for p in _source_files()
        if "kernels" not in p.stem and ("@njit" in (text := p.read_text()) or "@numba.njit" in text)
    ]
    assert not offenders, offenders


def _imported_modules(path: Path, modules: set[str], root: Path) -> set[str]:
    """The project modules ``path`` imports, by their dotted names: every import statement (module
    level, in a function, under `if TYPE_CHECKING:`), relative ones resolved; ``from P import x``
    counts as P.x when that is a module, else as P."""
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node, _ in _import_statements(path):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name in modules)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = parts[: len(parts) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                if f"{source}.{alias.name}" in modules:
                    found.add(f"{source}.{alias.name}")
                elif source in modules:
                    found.add(source)
    found.discard(name)
    return found


def import_circles(paths, root: Path = ROOT) -> list[list[str]]:
    """The import circles among the modules in ``paths`` (under ``root``): each strongly connected set
    of two or more modules (Tarjan), sorted."""
    files = {_module_name(p, root): p for p in paths}
    graph = {name: sorted(_imported_modules(p, set(files), root)) for name, p in files.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            members = stack[stack.index(v) :]
            del stack[stack.index(v) :]
            if len(members) > 1:
                circles.append(sorted(members))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(circles)


def test_no_import_circles_between_modules():
    """Inside a package and across them: a circle works only by import order (or not at all)."""
    circles = import_circles(_source_files())
    assert not circles, "import circles:\n" + "\n".join(" ↔ ".join(c) for c in circles)


def test_the_circle_finder_finds_a_circle(tmp_path):
    """The finder itself, on a package written for it: a ↔ b (one import lazy, one for annotations
    only, one relative) and c, which imports a but is in no circle."""
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("def f():\n    from pkg.b import g\n")
    (package / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import a\n")
    (package / "c.py").write_text("from pkg import a\n")
    assert import_circles(sorted(package.glob("*.py")), tmp_path) == [["pkg.a", "pkg.b"]]
