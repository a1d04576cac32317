"""The package's layers, written down where they are checked: no module imports from a higher layer.

Top to bottom (docs/architecture.md says what each holds). A module may import from its own layer
and the layers below it, at module level or lazily inside a function alike; an import that runs back
up is a dependency loop in waiting. The package root (`robot_dift/__init__.py`) stands above every
layer: it wires plugins that a lower layer opens by name (a saved VLA folder as a policy kind).
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "robot_dift"

LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("command line", ("cli",)),
    ("orchestration", ("quickstart", "grid")),
    (
        "jobs",
        ("train", "eval", "serve", "teacher", "diagnose", "bench", "latent", "export", "vla", "launch"),
    ),
    ("presets", ("presets", "train_config")),
    ("policy", ("policy",)),
    ("encoders", ("encoders",)),
    ("the paper's boxes", ("backbone", "distill", "readout")),
    ("data and simulators", ("data", "sim")),
    (
        "foundations",
        ("config", "constants", "errors", "io_utils", "rng", "records", "hub", "precision"),
    ),
]

# imports that still run back up, each an open item with the reason it is not fixed yet; the test
# fails on any other, and on one of these once it is gone (so the list only shrinks)
KNOWN: dict[tuple[str, str], str] = {}
MAX_FUNCTION_LINES = 120  # issue 26 item 6


def _layer_of() -> dict[str, int]:
    return {part: i for i, (_, parts) in enumerate(LAYERS) for part in parts}


def _part(module: str) -> str:
    return module.split(".")[1] if module.count(".") >= 1 else ""


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m.startswith("robot_dift.")}


def _edges() -> dict[tuple[str, str], list[str]]:
    edges: dict[tuple[str, str], list[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        part = rel.parts[1] if len(rel.parts) > 1 else ""
        if part == "__init__":
            continue
        for module in _imports(path):
            target = _part(module)
            if target != part:
                edges.setdefault((part, target), []).append(f"{rel} -> {module}")
    return edges


def test_every_part_of_the_package_has_a_layer():
    parts = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir() if p.suffix == ".py" or p.is_dir()}
    parts -= {"__init__", "__pycache__", "assets"}
    missing = sorted(parts - set(_layer_of()))
    assert not missing, f"parts of robot_dift without a layer in LAYERS: {missing}"


def test_no_module_imports_from_a_higher_layer():
    layer = _layer_of()
    upward = {
        (a, b): where
        for (a, b), where in _edges().items()
        if a in layer and b in layer and layer[b] < layer[a]
    }
    new = {edge: where for edge, where in upward.items() if edge not in KNOWN}
    assert not new, "imports running back up: " + "; ".join(w for ws in new.values() for w in ws)
    gone = sorted(set(KNOWN) - set(upward))
    assert not gone, f"fixed, so strike them from KNOWN: {gone}"


def test_no_function_is_longer_than_the_limit():
    long = [
        f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for path in sorted(PACKAGE.rglob("*.py"))
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them): " + "; ".join(long)


def test_the_root_registers_the_vla_policy_kind_under_its_own_marker():
    from robot_dift.policy import POLICY_KINDS, _resolve
    from robot_dift.vla.model import VLA_CONFIG, VLAPolicy

    assert _resolve(POLICY_KINDS[VLA_CONFIG]) == VLAPolicy.from_pretrained
