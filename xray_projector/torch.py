"""PyTorch binding: projections as a differentiable function of scene parameters.

An optional extra (``pip install xray-projector[torch]``); nothing else in the package
imports it. ``Projection(scene)`` is called with tensors replacing parts of the scene::

    from xray_projector.torch import Projection
    project = Projection(scene, output="line_integral")
    image = project(pose={"ball": pose}, mu={"bone": mu})   # (views, H, W)
    loss = ((image - measured) ** 2).sum(); loss.backward()

The forward renders with ``compute.render`` on an OpenCL device (float32), or, with
``reference=True``, with the float64 reference (what ``torch.autograd.gradcheck`` needs);
the backward is ``compute.gradients.vjp`` of the same scene on the same device, or on the
reference (docs/gradients.md).
Parameters, each a dict from object or material name to a tensor:

* ``vertices``: a mesh object's (N, 3) vertices (mm);
* ``control_points``: a NURBS object's (keys, nu, nv, 4) control points and weights (its
  grid and triangles stay those of the scene's object);
* ``pose``: (6,) tx, ty, tz (mm) and a rotation vector (rad), the object moved by
  ``x -> c + R(r)(x - c) + t`` about ``c = gradients.pose_center`` of the scene's object,
  after ``vertices`` or ``control_points``;
* ``mu``: a material's mu (1/mm; scenes without imaging settings).
"""

from __future__ import annotations

import numpy as np
import torch

from .compute.gradients import REFERENCE, ParameterisedScene

__all__ = ["Projection"]


class Projection:
    """``scene`` rendered as a function of the tensors passed at each call."""

    def __init__(self, scene, views=None, output="line_integral", device=None, reference=False):
        if reference and scene.imaging is not None:
            raise ValueError("reference: the float64 reference renders scenes without imaging settings")
        self.parameters = ParameterisedScene(scene)
        self.views = list(range(scene.geometry.views)) if views is None else [int(v) for v in views]
        self.output = output
        self.device = device
        self.reference = bool(reference)

    def __call__(self, vertices=None, control_points=None, pose=None, mu=None) -> torch.Tensor:
        given = {"vertices": vertices, "control_points": control_points, "pose": pose, "mu": mu}
        keys, tensors = [], []
        for kind, named in given.items():
            for name, tensor in (named or {}).items():
                if not isinstance(tensor, torch.Tensor):
                    raise TypeError(f"{kind}[{name!r}]: a torch tensor is needed, found {type(tensor).__name__}")
                self.parameters.check(kind, name, tuple(tensor.shape))
                keys.append((kind, name))
                tensors.append(tensor)
        return _ProjectionFunction.apply(self, keys, *tensors)

    def render(self, values: dict) -> np.ndarray:
        scene = self.parameters.scene_with(values)
        if self.reference:
            from .compute.reference import reference_render

            return reference_render(scene, self.views)[self.output]
        from .compute.rendering import render

        return render(scene, device=self.device, outputs=(self.output,), views=self.views)[self.output]


class _ProjectionFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, projection, keys, *tensors):
        values = {key: tensor.detach().cpu().numpy().astype(np.float64) for key, tensor in zip(keys, tensors)}
        ctx.projection, ctx.keys, ctx.values = projection, keys, values
        ctx.like = [(tensor.dtype, tensor.device) for tensor in tensors]
        image = projection.render(values)
        dtype = torch.float64 if projection.reference else torch.float32
        device = tensors[0].device if tensors else None
        return torch.as_tensor(np.ascontiguousarray(image), dtype=dtype, device=device)

    @staticmethod
    def backward(ctx, grad_output):
        cotangent = grad_output.detach().cpu().numpy().astype(np.float64)
        projection = ctx.projection
        grads = projection.parameters.gradients(ctx.values, cotangent, projection.views, projection.output,
                                                device=REFERENCE if projection.reference else projection.device)
        out = [torch.as_tensor(grads[key], dtype=dtype, device=device) for key, (dtype, device) in zip(ctx.keys, ctx.like)]
        return (None, None, *out)
