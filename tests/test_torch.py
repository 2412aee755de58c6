"""The optional PyTorch binding (xray_projector/torch.py).

``torch.autograd.gradcheck`` in double precision on a small scene with the float64
reference forward. PyTorch is an optional extra, not in requirements.txt (Blender's
environment mirrors it): where it is not installed the gradcheck test is skipped, naming
torch as the absent resource.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from analytic import circular_geometry, scene_dict
from xray_projector.compute import load_scene
from xray_projector.compute.shapes import primitives
from xray_projector.compute.shapes.nurbs.library import ellipsoid_net

PACKAGE = Path(__file__).resolve().parent.parent / "xray_projector"


def test_only_the_binding_imports_torch():
    """The core and the Blender layer never import torch, not even lazily."""
    importing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            if any(name.split(".")[0] == "torch" for name in names):
                importing.append(path.relative_to(PACKAGE).as_posix())
    assert sorted(set(importing)) == ["torch.py"]


def _scene():
    box = primitives.box((-12.0, -9.0, -8.0), (6.0, 10.0, 8.0))
    ball = primitives.icosphere((5.0, 2.0, 1.0), 7.0, subdivisions=1)
    data = scene_dict([("box", "soft", 0, *box), ("ball", "bone", 2, *ball)], {"soft": 0.02, "bone": 0.05},
                      circular_geometry(detector=(10, 8), pixel_size=(3.0, 3.0), views=2, arc=90.0))
    data["objects"].append({"name": "shell", "type": "nurbs_surface", "material": "bone", "priority": 1,
                            "control_points": ellipsoid_net((-4.0, -2.0, 0.0), (6.0, 5.0, 4.0)).tolist(),
                            "order": [3, 3], "knot_mode": ["bezier", "endpoint+bezier"], "cyclic": [True, False],
                            "grid": [8, 5]})
    return load_scene(data)


def test_gradcheck_in_double():
    torch = pytest.importorskip("torch", reason="PyTorch (the optional 'torch' extra) is not installed")
    from xray_projector.torch import Projection

    scene = _scene()
    project = Projection(scene, reference=True)
    box, _, shell = scene.objects
    rng = np.random.default_rng(0)
    inputs = (
        torch.tensor(box.vertices + rng.normal(scale=0.2, size=box.vertices.shape), dtype=torch.float64,
                     requires_grad=True),
        torch.tensor([0.5, -0.3, 0.2, 0.05, -0.04, 0.03], dtype=torch.float64, requires_grad=True),
        torch.tensor(shell.surface.keyed, dtype=torch.float64, requires_grad=True),
        torch.tensor(0.05, dtype=torch.float64, requires_grad=True),
    )

    def forward(vertices, pose, control_points, mu):
        return project(vertices={"box": vertices}, pose={"ball": pose}, control_points={"shell": control_points},
                       mu={"bone": mu})

    assert torch.autograd.gradcheck(forward, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
