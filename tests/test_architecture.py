"""The package's layers, written down where they are checked: no module imports from a higher layer.

Top to bottom (docs/architecture.md says what each holds). A module may import from its own layer
and the layers below it, at module level or lazily inside a function alike; an import that runs back
up is a dependency loop in waiting.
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
    ("presets", ("presets",)),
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
KNOWN: dict[tuple[str, str], str] = {
    (
        "presets",
        "train",
    ): "resolve_train builds TrainConfig, which lives in train/config.py (issue 26 item 2)",
    ("encoders", "presets"): "encoders/extract.py (`robot-dift extract`) resolves a preset (issue 26 item 2)",
    ("bench", "cli"): "bench/harness.py times commands through robot_dift.cli.main",
    ("policy", "vla"): "policy.load_policy opens a saved VLA folder (robot_dift.vla) as its own policy kind",
}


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
