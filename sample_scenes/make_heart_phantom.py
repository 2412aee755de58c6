"""Write heart_phantom.json: a beating, heart-like phantom of 23 cubic NURBS surfaces.

Modelled on the paper's XCAT heart scene (Fig. 4), not on anatomy data:
four chambers (myocardium + blood pool each), great vessels, pulmonary
veins and four contrast-filled coronary arteries, about 15 cm across.

* Surfaces are cubic B-splines like XCAT's: chambers are closed blobs
  (uniform cyclic around, endpoint pole to pole, pole rows collapsed), vessels
  are tubes (cyclic around, endpoint along, open ends capped by the
  tessellation).
* Motion: 8 keyed shapes over one 1 s heartbeat, "time_mode": "cyclic"
  (the key after the last is the first again). Ventricles contract in
  systole, atria fill meanwhile, vessels and coronaries ride along.
* Priorities: coronaries (contrast) 4 > vessels 3 > blood pools 2 >
  myocardium 1, so each blood pool carves its cavity out of its wall.
* Materials, mu in 1/mm at 70 keV: water 0.01929/mm scaled by density:
  blood 1.06, heart tissue 1.05, contrast 4.0.
* Geometry: circular, SID 800, SDD 1200, 640 x 480 pixels of 0.75 mm,
  360 views over one heartbeat ("times").

Control points go to heart_phantom/<name>.npy beside the scene
(keys x nu x nv x 4, float64).

Usage: python sample_scenes/make_heart_phantom.py [output.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from xray_projector.compute.shapes.nurbs.library import BLOB_SPEC, TUBE_SPEC, blob_net, rotation_matrix, tube_net
from xray_projector.compute.scene.files import paper_geometry, write_scene_file

WATER_MU = 0.01929
MATERIALS = {
    "blood": {"mu": round(WATER_MU * 1.06, 8)},
    "heart": {"mu": round(WATER_MU * 1.05, 8)},
    "contrast": {"mu": round(WATER_MU * 4.0, 8)},
}
KEYS = 8
PERIOD = 1.0  # s, one heartbeat
VIEWS = 360
KEY_TIMES = [PERIOD * k / KEYS for k in range(KEYS)]

# heart frame: the long axis of the ventricles points left, forward and down
HEART_ROTATION = rotation_matrix((0.0, 35.0, 25.0))
LV_CENTER = np.array([12.0, 0.0, -8.0])


def ventricle_scale(t: float) -> float:
    """Ventricular size over the beat: systole around t = 0.3 s."""
    phase = 2 * np.pi * t / PERIOD
    return 1.0 - 0.09 * (0.5 - 0.5 * np.cos(phase)) - 0.03 * np.sin(phase)


def atrium_scale(t: float) -> float:
    phase = 2 * np.pi * (t - 0.15) / PERIOD
    return 1.0 + 0.07 * (0.5 - 0.5 * np.cos(phase))


def shift(t: float) -> np.ndarray:
    """The whole heart sways a little (mm)."""
    phase = 2 * np.pi * t / PERIOD
    return np.array([1.5 * np.sin(phase), 1.0 * np.sin(phase + 0.7), 2.0 * (0.5 - 0.5 * np.cos(phase))])


def scaled(points: np.ndarray, center, factor: float, t: float, axial: float = 0.5) -> np.ndarray:
    """Scale about ``center``: fully across the long axis, ``axial`` along it."""
    out = points.copy()
    axis = HEART_ROTATION[:, 2]
    rel = points[..., :3] - center
    along = rel @ axis
    across = rel - along[..., None] * axis
    f_along = 1.0 + axial * (factor - 1.0)
    out[..., :3] = center + across * factor + along[..., None] * axis * f_along + shift(t)
    return out


def egg(theta, phi):
    """Narrower towards the apex (phi -> -pi/2)."""
    return 1.0 + 0.12 * np.sin(phi)


def chamber(center, radii, rotation, t, scale_fn, around=10, along=8, bulge=egg):
    net = blob_net(center, radii, rotation, around=around, along=along, bulge=bulge)
    return scaled(net, np.asarray(center), scale_fn(t), t)


def resample(points, count: int) -> np.ndarray:
    """``count`` points evenly spaced along the polyline (ends kept)."""
    line = np.asarray(points, dtype=np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(s, arc, line[:, k]) for k in range(3)], axis=1)


def vessel(points, radius, t, scale_fn=None, anchor=None, around=8, count=6):
    line = resample(points, max(count, len(points)))
    if scale_fn is not None:
        line = scaled(np.concatenate([line, np.ones((len(line), 1))], axis=1), anchor, scale_fn(t), t)[:, :3]
    else:
        line = line + shift(t)
    return tube_net(line, radius, around=around)


def heart_frame(points) -> np.ndarray:
    """Points given in the ventricles' frame (z' = long axis, apex at -z') to world."""
    return np.asarray(points, dtype=np.float64) @ HEART_ROTATION.T + LV_CENTER


def surfaces_at(t: float) -> dict:
    """Control nets of every surface at key time t (name -> (nu, nv, 4))."""
    r = HEART_ROTATION
    s = {}
    # ventricles
    s["lv_myocardium"] = chamber(LV_CENTER, (36, 36, 52), r, t, ventricle_scale)
    s["lv_blood"] = chamber(LV_CENTER + r @ [0, 0, 4], (25, 25, 40), r, t, ventricle_scale)
    rv_center = LV_CENTER + r @ [-30, 22, 2]
    rv_rot = r @ rotation_matrix((0, 0, 30))
    s["rv_myocardium"] = chamber(rv_center, (26, 40, 48), rv_rot, t, ventricle_scale)
    s["rv_blood"] = chamber(rv_center + r @ [-3, 3, 3], (19, 33, 41), rv_rot, t, ventricle_scale)
    # atria above the ventricles (towards +z' / base)
    la_center = LV_CENTER + r @ [8, -22, 58]
    ra_center = LV_CENTER + r @ [-40, -5, 52]
    s["la_wall"] = chamber(la_center, (27, 22, 21), r, t, atrium_scale, bulge=None)
    s["la_blood"] = chamber(la_center, (23, 18, 17), r, t, atrium_scale, bulge=None)
    s["ra_wall"] = chamber(ra_center, (25, 24, 26), r, t, atrium_scale, bulge=None)
    s["ra_blood"] = chamber(ra_center, (21, 20, 22), r, t, atrium_scale, bulge=None)
    # great vessels (world coordinates, heart at the origin, +z up)
    aortic_root = LV_CENTER + r @ [-6, 10, 40]
    s["aorta"] = vessel([aortic_root, aortic_root + [2, 0, 22], [-4, 4, 78], [-18, -16, 92], [-26, -38, 84], [-28, -50, 62]], 13.0, t)
    s["descending_aorta"] = vessel([[-28, -50, 66], [-28, -54, 30], [-27, -56, -10], [-26, -57, -55]], 11.0, t)
    pt_root = rv_center + r @ [-2, 16, 40]
    pt_top = pt_root + [6, -2, 36]
    s["pulmonary_trunk"] = vessel([pt_root, pt_root + [2, 0, 18], pt_top], 12.0, t)
    s["left_pulmonary_artery"] = vessel([pt_top - [0, 0, 6], pt_top + [16, -10, 6], pt_top + [34, -26, 0], pt_top + [48, -36, -8]], 9.0, t)
    s["right_pulmonary_artery"] = vessel([pt_top - [0, 0, 6], pt_top + [-16, -12, 4], pt_top + [-36, -26, -2], pt_top + [-54, -34, -8]], 9.0, t)
    s["superior_vena_cava"] = vessel([ra_center + [0, 0, 8], ra_center + [-2, -4, 30], ra_center + [-4, -6, 70]], 10.0, t)
    s["inferior_vena_cava"] = vessel([ra_center + [0, 0, -6], ra_center + [2, -6, -40], ra_center + [4, -10, -95]], 12.0, t)
    for name, direction in (
        ("pulmonary_vein_lu", [30, -18, 10]),
        ("pulmonary_vein_ll", [28, -22, -12]),
        ("pulmonary_vein_ru", [-24, -26, 12]),
        ("pulmonary_vein_rl", [-22, -30, -10]),
    ):
        d = np.asarray(direction, dtype=np.float64)
        s[name] = vessel([la_center, la_center + 0.5 * d, la_center + d, la_center + 1.5 * d], 6.0, t, atrium_scale, la_center)
    # coronary arteries on the epicardium (heart frame; ride with the ventricles)
    lm = heart_frame([[-8, 20, 40], [0, 30, 38], [8, 36, 34]])
    s["left_main_coronary"] = vessel(lm, 2.5, t, ventricle_scale, LV_CENTER)
    phi = np.linspace(0.0, 1.0, 8)
    lad = heart_frame(np.stack([-14 + 4 * phi, 37 - 6 * phi, 34 - 82 * phi], axis=1))
    s["lad_coronary"] = vessel(lad, 2.0, t, ventricle_scale, LV_CENTER)
    ang = np.linspace(np.radians(100), np.radians(-40), 8)
    lcx = heart_frame(np.stack([39 * np.cos(ang), 39 * np.sin(ang), 30 - 6 * np.linspace(0, 1, 8)], axis=1))
    s["lcx_coronary"] = vessel(lcx, 2.0, t, ventricle_scale, LV_CENTER)
    ang = np.linspace(np.radians(110), np.radians(250), 8)
    rca = heart_frame(np.stack([-30 + 42 * np.cos(ang), 20 + 42 * np.sin(ang), 36 - 14 * np.linspace(0, 1, 8)], axis=1))
    s["rca_coronary"] = vessel(rca, 2.2, t, ventricle_scale, LV_CENTER)
    return s


def material_of(name: str) -> tuple[str, int]:
    if name.endswith("_coronary"):
        return "contrast", 4
    if name.endswith(("myocardium", "_wall")):
        return "heart", 1
    if name.endswith("_blood"):
        return "blood", 2
    return "blood", 3  # vessels


def build(rel: str) -> tuple[dict, dict]:
    """The scene dict and its control points ({path relative to the scene file: array})."""
    keyed = [surfaces_at(t) for t in KEY_TIMES]
    names = list(keyed[0])
    objects = []
    arrays = {}
    for name in names:
        arrays[f"{rel}/{name}.npy"] = np.stack([k[name] for k in keyed])  # keys x nu x nv x 4
        material, priority = material_of(name)
        spec = TUBE_SPEC if material != "heart" and priority != 2 else BLOB_SPEC
        objects.append(
            {
                "name": name,
                "type": "nurbs_surface",
                "material": material,
                "priority": priority,
                "control_points": f"{rel}/{name}.npy",
                "order": spec["order"],
                "knot_mode": spec["knot_mode"],
                "cyclic": spec["cyclic"],
                "times": KEY_TIMES,
                "time_mode": "cyclic",
                "time_interpolation": "interpolating",
                "period": PERIOD,
            }
        )
    geometry = paper_geometry(VIEWS, start_angle=0.0, arc=360.0, times=[PERIOD * k / VIEWS for k in range(VIEWS)])
    scene = {
        "format": "xray-projector-scene",
        "version": 1,
        "description": "Beating heart-like phantom, 23 cubic NURBS surfaces, one 1 s heartbeat over 360 views; "
        "made by sample_scenes/make_heart_phantom.py",
        "materials": MATERIALS,
        "objects": objects,
        "geometry": geometry,
        "i0": 1.0,
    }
    return scene, arrays


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).with_name("heart_phantom.json")
    scene, arrays = build(out.stem)
    write_scene_file(out, scene, arrays)
    total = sum((out.parent / o["control_points"]).stat().st_size for o in scene["objects"])
    print(f"wrote {out}: {len(scene['objects'])} surfaces, {total / 1024:.0f} KiB of control points in {out.stem}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
