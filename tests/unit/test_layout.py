"""The shape of the code (ARCHITECTURE.md): which package may import which, and short files.

Read from the source with `ast` (every import, module level or inside a function), so a new
import against the layering fails here, not in a review.
"""

import ast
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


def _unit(module: str) -> str | None:
    """The layering unit of a dotted module name (service.<stage>, or a top-level package)."""
    parts = module.split(".")
    if parts[0] == "service":
        # service/__init__.py and service/__main__.py: the package's entry (like the CLI)
        return ".".join(parts[:2]) if len(parts) > 1 and not parts[1].startswith("__") else "service"
    return parts[0] if parts[0] in SOURCE_PACKAGES else None


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):  # `if TYPE_CHECKING:` imports are for annotations only
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            node.body = []
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def _source_files():
    for package in SOURCE_PACKAGES:
        yield from sorted((ROOT / package).rglob("*.py"))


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
