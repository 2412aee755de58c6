"""Ground truth from Blender itself: our evaluator reproduces what Blender draws.

Builds NURBS surfaces in bpy (in a subprocess, so bpy stays out of the test
process), sets every order/flag combination, and compares Blender's
tessellated vertices with ours sampled the way Blender samples
(points * resolution per direction, step /(n-1), cyclic /n). Skipped where
bpy is not installed.
"""

import importlib.util
import json
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy not installed")

SCRIPT = textwrap.dedent(
    r"""
    import itertools, json, sys
    import numpy as np
    import bpy
    from xray_projector.compute.shapes.nurbs.basis import Direction, NurbsPatch, blender_knot_problem

    def make_surface(nu, nv):
        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.surface.primitive_nurbs_surface_surface_add()
        ob = bpy.context.object
        cuts = 0
        while 4 + 3 * cuts < max(nu, nv):
            cuts += 1
        if cuts:
            bpy.ops.object.mode_set(mode='EDIT')
            bpy.ops.curve.select_all(action='SELECT')
            bpy.ops.curve.subdivide(number_cuts=cuts)
            bpy.ops.object.mode_set(mode='OBJECT')
        for direction, target in (("u", nu), ("v", nv)):
            while True:
                sp = ob.data.splines[0]
                pu, pv = sp.point_count_u, sp.point_count_v
                if (pu if direction == "u" else pv) <= target:
                    break
                for k, p in enumerate(sp.points):
                    i, j = k % pu, k // pu
                    p.select = (i == pu - 1) if direction == "u" else (j == pv - 1)
                bpy.ops.object.mode_set(mode='EDIT')
                bpy.ops.curve.delete(type='VERT')
                bpy.ops.object.mode_set(mode='OBJECT')
        return ob

    rng = np.random.default_rng(7)
    results = []
    for nu, nv in [(5, 4), (6, 7), (9, 6)]:
        ob = make_surface(nu, nv)
        sp = ob.data.splines[0]
        assert (sp.point_count_u, sp.point_count_v) == (nu, nv)
        ii, jj = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        net = np.zeros((nu, nv, 4))
        net[..., 0] = ii + rng.normal(0, 0.2, ii.shape)
        net[..., 1] = jj + rng.normal(0, 0.2, ii.shape)
        net[..., 2] = rng.normal(0, 0.5, ii.shape)
        net[..., 3] = rng.uniform(0.5, 2.0, ii.shape)
        for k, p in enumerate(sp.points):
            p.co = tuple(net[k % nu, k // nu])  # Blender: index v * point_count_u + u
        for order_u, order_v in [(2, 3), (3, 4), (4, 2), (5, 3), (6, 4)]:
            for fu in itertools.product([False, True], repeat=3):
                fv = (fu[1], not fu[2], fu[0])
                if blender_knot_problem(nu, order_u, *fu) or blender_knot_problem(nv, order_v, *fv):
                    continue
                sp.order_u, sp.order_v = order_u, order_v
                sp.use_endpoint_u, sp.use_bezier_u, sp.use_cyclic_u = fu
                sp.use_endpoint_v, sp.use_bezier_v, sp.use_cyclic_v = fv
                sp.resolution_u, sp.resolution_v = 3, 2
                ob.data.update_tag()
                evaluated = ob.evaluated_get(bpy.context.evaluated_depsgraph_get())
                mesh = evaluated.to_mesh()
                theirs = np.array([v.co[:] for v in mesh.vertices])
                evaluated.to_mesh_clear()
                du = Direction.from_blender(nu, order_u, *fu)
                dv = Direction.from_blender(nv, order_v, *fv)
                ours = NurbsPatch(net, du, dv).evaluate_grid(
                    du.uniform_parameters(nu * 3), dv.uniform_parameters(nv * 2)
                ).reshape(-1, 3)
                d = np.sqrt(((theirs[:, None] - ours[None]) ** 2).sum(-1))
                results.append([nu, nv, order_u, order_v, list(fu), list(fv), len(theirs), len(ours),
                                float(max(d.min(0).max(), d.min(1).max()))])
    json.dump(results, sys.stdout)
    """
)


def test_evaluation_matches_blender():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(results) > 60
    for nu, nv, ou, ov, fu, fv, n_theirs, n_ours, dist in results:
        assert n_theirs == n_ours, (nu, nv, ou, ov, fu, fv)
        # Blender evaluates in float32: coordinates up to ~10, so ~1e-5 agreement
        assert dist < 2e-4, (nu, nv, ou, ov, fu, fv, dist)
