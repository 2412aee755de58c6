"""The package's layers: every import, lazy ones inside functions included, goes down or sideways
within its own folder, never up (docs/architecture.md).

Read from the source with ``ast``, so an import that would run only on some path counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "xray_projector"

# Lowest first. A module may import modules of a lower layer, and of its own layer only
# inside its own folder (shapes/ and physics/ share a layer but not each other).
LAYERS = [
    ("xray_projector._version", "xray_projector.compute.errors", "xray_projector.compute.geometry",
     "xray_projector.compute.checks", "xray_projector.compute.toolkit_geometry"),
    ("xray_projector.compute.scene",),
    ("xray_projector.compute.shapes", "xray_projector.compute.physics"),
    ("xray_projector.compute.loading",),
    ("xray_projector.compute.reference",),
    ("xray_projector.compute.opencl",),
    ("xray_projector.compute.rendering",),
    ("xray_projector.compute.gradients",),
    ("xray_projector.compute.reconstruction", "xray_projector.compute.io"),
    ("xray_projector.compute.sweeps",),
    ("xray_projector.compute.cli", "xray_projector.compute"),
    ("xray_projector.addon",),
    ("xray_projector",),
]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports(path: Path) -> set[str]:
    """Every module of the package that ``path`` imports, anywhere in the file."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] == "xray_projector":
                # "from . import detector" imports the module detector, not the package
                found |= {f"{target}.{a.name}" if is_module(f"{target}.{a.name}") else target for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "xray_projector"}
    return found


def layer_of(name: str) -> tuple[int, str]:
    """(layer index, the folder or module that places it) by the longest matching prefix."""
    best = None
    for index, layer in enumerate(LAYERS):
        for prefix in layer:
            if (name == prefix or name.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[1])):
                best = (index, prefix)
    assert best is not None, f"{name} is in no layer: add it to LAYERS and docs/architecture.md"
    return best


def test_every_module_has_a_layer_and_imports_only_down_or_within_its_folder():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        source = module_name(path)
        source_layer, source_home = layer_of(source)
        for target in sorted(imports(path)):
            target_layer, target_home = layer_of(target)
            if target_layer > source_layer or (target_layer == source_layer and target_home != source_home
                                               and source_layer != 0):
                upward.append(f"{source} -> {target}")
    assert upward == []


def test_the_layer_reader_sees_lazy_and_relative_imports():
    """The check itself: relative imports at the top and inside functions are found, and
    ``from .. import compute`` names the subpackage, not the package above it."""
    assert "xray_projector.compute.physics.tube" in imports(PACKAGE / "compute" / "physics" / "spectrum.py")
    job = PACKAGE / "addon" / "job.py"
    assert "def engine" in job.read_text() and "xray_projector.compute" in imports(job)  # lazy, in engine()
    assert "xray_projector" not in imports(job)
    assert layer_of("xray_projector.compute.opencl.device")[0] > layer_of("xray_projector.compute.physics.tube")[0]


def test_every_module_is_named_in_docs_architecture():
    """docs/architecture.md's module table names each module by its path below xray_projector/."""
    text = (PACKAGE.parent / "docs" / "architecture.md").read_text(encoding="utf-8")
    missing = [path.relative_to(PACKAGE).as_posix() for path in sorted(PACKAGE.rglob("*.py"))
               if f"`{path.relative_to(PACKAGE).as_posix()}`" not in text]
    assert missing == []
