"""The scatter estimate (compute/physics/scatter.py, kernels/scatter.cl; issue 18) against the
numpy Monte Carlo of tests/scatter_reference.py on its 200 mm water cylinder: the first order
against the Monte Carlo's first-order scatter (photons stopped at their second interaction), the
first order with the multiple-scatter kernels (physics/multiple_scatter.py) against all orders,
and its scene fields."""

from __future__ import annotations

import numpy as np
import pytest

from scatter_reference import (Setup, Slab, Water, box_entry, box_exit, cylinder_entry, pixel_rays, transport,
                               transport_slab)

pytest.importorskip("pyopencl")

from xray_projector.compute import load_scene, render  # noqa: E402
from xray_projector.compute.errors import SceneError  # noqa: E402

SPECTRUM = "sample_scenes/tube_120kvp_2.5mmAl.csv"
# Issue 18 asks for 10 % at the centre. The first order is held to its model error against the
# float64 volume integral (3 %, test_first_order_scatter_equals_the_volume_integral) plus two of the
# Monte Carlo's standard errors (2.5 % at 60 keV, 6 % at 120 kVp, 5 % with the grid, 9 % for the slab);
# the profile's 64 mm segments, noisier, to 12 % (the slab's, whose mirrored segments differ by 20 % in
# the Monte Carlo, to 25 %). Measured (docs/physics.md's table): +1 %, +5 %, -4 %, +6 % (120 kVp behind the
# grid) and +13 % (the slab, 1.4 sigma).
MODEL_ERROR = 0.03
TOLERANCE_PROFILE = 0.12
SLAB_TOLERANCE_PROFILE = 0.25


def centre_tolerance(mc_centre: float, mc_sigma: float) -> float:
    return MODEL_ERROR + 2 * mc_sigma / mc_centre


def cylinder_mesh(radius: float, half_height: float, sides: int = 256):
    """A closed prism along z whose polygon has the circle's area (radius scaled)."""
    scale = np.sqrt(2 * np.pi / (sides * np.sin(2 * np.pi / sides)))
    angles = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([radius * scale * np.cos(angles), radius * scale * np.sin(angles)], 1)
    vertices = np.concatenate([np.c_[ring, np.full(sides, -half_height)], np.c_[ring, np.full(sides, half_height)],
                               [[0, 0, -half_height], [0, 0, half_height]]])
    triangles = []
    for k in range(sides):
        n = (k + 1) % sides
        triangles += [[k, n, sides + n], [k, sides + n, sides + k], [2 * sides, n, k], [2 * sides + 1, sides + k, sides + n]]
    return vertices.tolist(), triangles


def setup_matrix(setup: Setup) -> list:
    """The Monte Carlo's geometry: source at (0, -sid, 0), u along +x, v along -z, centred."""
    width, height = setup.detector
    focal = setup.sdd / setup.pixel_mm
    k = np.array([[focal, 0, width / 2 - 0.5], [0, focal, height / 2 - 0.5], [0, 0, 1]])
    rotation = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    source = np.array([0.0, -setup.sid, 0.0])
    return (k @ np.c_[rotation, -rotation @ source]).tolist()


def cylinder_scene(setup: Setup, spectrum, scatter) -> dict:
    vertices, triangles = cylinder_mesh(setup.radius, setup.half_height)
    return {"format": "xray-projector-scene", "version": 1,
            "materials": {"water": {"composition": "H2O", "density": 1.0}},
            "objects": [{"name": "cylinder", "material": "water", "vertices": vertices, "triangles": triangles}],
            "geometry": {"type": "matrices", "detector": list(setup.detector), "pixel_size": [setup.pixel_mm] * 2,
                         "matrices": [setup_matrix(setup)]},
            "spectrum": spectrum, "scatter": scatter}


def lambert_beer_primary(setup: Setup, energies, photons, count: int):
    """bench/scatter_reference.py's expected primary of ``transport`` (per pixel-centre ray)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "bench" / "scatter_reference.py"
    spec = importlib.util.spec_from_file_location("bench_scatter_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    from scatter_reference import Water

    return module.lambert_beer_primary(setup, Water(), energies, photons, count)


def spectrum_rows():
    rows = np.loadtxt(SPECTRUM, delimiter=",", comments="#", skiprows=2)
    keep = (rows[:, 1] > 0) & (rows[:, 0] >= 10.0)
    return rows[keep, 0], rows[keep, 1]


CENTRE = (slice(20, 28), slice(28, 36))  # the central 64 x 64 mm of the 64 x 48 detector of 8 mm pixels
BAND = slice(20, 28)  # rows of the central 64 mm band, profile in 8 segments of 64 mm


def spr_centre_and_profile(scatter, primary):
    profile = (scatter[BAND].reshape(8, 8, 8).sum(axis=(0, 2)) / primary[BAND].reshape(8, 8, 8).sum(axis=(0, 2)))
    return scatter[CENTRE].sum() / primary[CENTRE].sum(), profile


GRID = {"ratio": 8.0, "lines_per_cm": 40.0, "primary_transmission": 0.7}


def monte_carlo_spr(setup: Setup, spectrum, count: int, seeds, first_order: bool):
    """The Monte Carlo's SPR at the centre, its standard error over the runs of ``seeds`` and its
    profile, against the Lambert-Beer primary; ``spectrum`` 60.0 (keV) or "120 kVp"."""
    energies, photons = ([60.0], [1.0]) if spectrum == 60.0 else spectrum_rows()
    runs = [transport(setup, energies, photons, count, seed=seed, first_order=first_order)[1] for seed in seeds]
    primary = lambert_beer_primary(setup, energies, photons, count)
    reference = [spr_centre_and_profile(run, primary) for run in runs]
    centres = [r[0] for r in reference]
    return np.mean(centres), np.std(centres, ddof=1) / np.sqrt(len(runs)), np.mean([r[1] for r in reference], axis=0)


def estimated_spr(setup: Setup, spectrum, scatter: dict):
    """The estimate's SPR at the centre and its profile for the cylinder of ``setup``."""
    scene = load_scene(cylinder_scene(setup, spectrum if spectrum == 60.0 else {"csv": SPECTRUM}, scatter), base_dir=".")
    out = render(scene, outputs=("intensity",))
    scatter_image = out["scatter"][0].astype(np.float64)
    return spr_centre_and_profile(scatter_image, out["intensity"][0] - scatter_image)


@pytest.mark.parametrize("spectrum, grid", [(60.0, None), ("120 kVp", None), (60.0, GRID), ("120 kVp", GRID)])
def test_first_order_scatter_agrees_with_the_monte_carlo(spectrum, grid):
    """SPR at the centre and along the central band against the Monte Carlo's first-order scatter
    (seeded, 3 runs of 600,000 photons, with the grid 10 of a million; the spread of the runs is its uncertainty, 2.5 % at 60 keV and
    6 % at 120 kVp); cells of one pixel (the model, not its coarse grid); half or twice the estimate
    fails. With the grid the Monte Carlo weighs each photon by the same ideal grid's transmission
    of its direction; the primary transmission cancels in the SPR (the flat field has it too)."""
    setup = Setup(grid_ratio=grid["ratio"] if grid else 0.0)
    count = 1_000_000 if grid else 600_000  # the grid leaves fewer photons: more of them for the same noise
    seeds = tuple(range(11, 21)) if grid else (11, 12, 13)
    mc_centre, mc_sigma, mc_profile = monte_carlo_spr(setup, spectrum, count, seeds, first_order=True)
    centre, profile = estimated_spr(setup, spectrum, {"cell_px": 1, "multiple": False, **({"grid": grid} if grid else {})})
    print(f"{spectrum}, grid {grid}: SPR centre {centre:.3f}, Monte Carlo {mc_centre:.3f} +- {mc_sigma:.3f}; "
          f"profile {np.round(profile, 3)} against {np.round(mc_profile, 3)}")
    tolerance = centre_tolerance(mc_centre, mc_sigma)
    assert abs(centre / mc_centre - 1) < tolerance
    assert abs(2 * centre / mc_centre - 1) > tolerance and abs(0.5 * centre / mc_centre - 1) > tolerance
    inside = mc_profile > 0.1  # the segments behind the cylinder
    assert np.all(np.abs(profile[inside] / mc_profile[inside] - 1) < TOLERANCE_PROFILE)


# All orders: the first-order estimate plus the multiple-scatter kernels (water-slab pencil beams,
# physics/multiple_scatter.py, not fitted to these phantoms) against every order of the Monte
# Carlo, held to issue 18's 10 % at the centre and 20 % along the profile, the centre's plus the Monte
# Carlo's noise (its 5 runs' spread understates it: 60 keV behind the grid gives 0.208 +- 0.003 here,
# 0.230 +- 0.003 in 40 runs). Measured (docs/physics.md, "Multiple scatter"): +4.5 %, -1.5 %, +10 % and
# -4.4 % at the centre (the slab with bone -10 %), profiles within 11 %; with the infinite slab's grid
# shares relative to the pencil (a parallel grid's) 120 kVp behind the grid was -17 % and 23 % along the
# profile; the first order alone is 34-61 % low.
TOLERANCE_TOTAL_CENTRE = 0.15
TOLERANCE_TOTAL_PROFILE = 0.2


@pytest.mark.parametrize("spectrum, grid", [(60.0, None), ("120 kVp", None), (60.0, GRID), ("120 kVp", GRID)])
def test_all_orders_of_scatter_agree_with_the_monte_carlo(spectrum, grid):
    """SPR at the centre and along the central band, default cells (2 pixels, 16 mm), against
    the Monte Carlo's scatter of every order (5 runs of a million photons; their spread is its
    uncertainty). The first order alone misses the centre by more than the tolerance, so the test
    cannot pass without the multiple scatter."""
    setup = Setup(grid_ratio=grid["ratio"] if grid else 0.0)
    mc_centre, mc_sigma, mc_profile = monte_carlo_spr(setup, spectrum, 1_000_000, (31, 32, 33, 34, 35),
                                                      first_order=False)
    scatter = {"grid": grid} if grid else {}
    centre, profile = estimated_spr(setup, spectrum, scatter)
    first_only, _ = estimated_spr(setup, spectrum, {**scatter, "multiple": False})
    assert_all_orders_agree(f"{spectrum}, grid {grid}", (centre, first_only, profile), (mc_centre, mc_sigma, mc_profile))


def assert_all_orders_agree(label: str, estimate, monte_carlo):
    """``estimate`` (SPR at the centre, the same without multiple scatter, profile) against the
    Monte Carlo's every order (SPR at the centre, its standard error, profile)."""
    centre, first_only, profile = estimate
    mc_centre, mc_sigma, mc_profile = monte_carlo
    print(f"{label}: SPR centre {centre:.3f} (first order {first_only:.3f}), Monte Carlo, all orders "
          f"{mc_centre:.3f} +- {mc_sigma:.3f}; profile {np.round(profile, 3)} against {np.round(mc_profile, 3)}")
    assert TOLERANCE_TOTAL_CENTRE > 2 * mc_sigma / mc_centre
    assert abs(centre / mc_centre - 1) < TOLERANCE_TOTAL_CENTRE
    assert abs(first_only / mc_centre - 1) > TOLERANCE_TOTAL_CENTRE
    inside = mc_profile > 0.1
    assert np.all(np.abs(profile[inside] / mc_profile[inside] - 1) < TOLERANCE_TOTAL_PROFILE)


def water_ball_scene(**imaging) -> dict:
    from xray_projector.compute.shapes.primitives import uv_sphere

    vertices, triangles = uv_sphere(radius=50.0, n_theta=12, n_phi=24)
    setup = Setup(detector=(16, 12), pixel_mm=16.0)
    return {"format": "xray-projector-scene", "version": 1,
            "materials": {"water": {"composition": "H2O", "density": 1.0}, "fixed": {"mu": 0.02}},
            "objects": [{"name": "ball", "material": "water", "vertices": vertices.tolist(),
                         "triangles": triangles.tolist()}],
            "geometry": {"type": "matrices", "detector": list(setup.detector), "pixel_size": [setup.pixel_mm] * 2,
                         "matrices": [setup_matrix(setup)]}, **imaging}


def test_scatter_is_off_unless_asked_and_adds_to_the_intensity_before_noise():
    plain = render(load_scene(water_ball_scene(spectrum=60.0)), outputs=("intensity",))
    assert "scatter" not in plain
    assert load_scene(water_ball_scene(scatter={"enabled": False})).imaging.scatter is None
    out = render(load_scene(water_ball_scene(spectrum=60.0, scatter={})), outputs=("intensity", "counts"))
    np.testing.assert_allclose(out["intensity"][0] - out["scatter"][0], plain["intensity"][0], rtol=1e-5)
    assert out["scatter"][0].min() > 0
    noisy = load_scene(water_ball_scene(spectrum=60.0, scatter={}, n0=1e6))
    counts = render(noisy, outputs=("counts",))["counts"][0]
    # counts over the flat field's 1e6 photons are the intensity with scatter, within Poisson noise
    expected = out["intensity"][0] * 1e6
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))


def test_a_grid_passes_the_primary_share_and_removes_scatter():
    """The flat field is taken through the grid, so the primary's intensity stays; scatter falls
    with the grid ratio and not with the primary transmission (the interspace passes both alike)."""
    open_ = render(load_scene(water_ball_scene(spectrum=60.0, scatter={})), outputs=("intensity",))
    kept = {}
    for ratio, transmission in ((8.0, 0.7), (8.0, 0.5), (16.0, 0.7)):
        grid = {"ratio": ratio, "lines_per_cm": 40.0, "primary_transmission": transmission}
        behind = render(load_scene(water_ball_scene(spectrum=60.0, scatter={"grid": grid})), outputs=("intensity",))
        np.testing.assert_allclose(behind["intensity"][0] - behind["scatter"][0],
                                   open_["intensity"][0] - open_["scatter"][0], rtol=1e-5)
        kept[ratio, transmission] = behind["scatter"][0].sum() / open_["scatter"][0].sum()
    assert kept[8.0, 0.7] == pytest.approx(kept[8.0, 0.5], rel=1e-5)
    assert kept[16.0, 0.7] < kept[8.0, 0.7] < 0.8


@pytest.mark.parametrize("change, message", [
    ({"scatter": {"grid": {"ratio": 8}}}, "lines_per_cm"),
    ({"scatter": {"grid": {"ratio": 8, "lines_per_cm": 40, "primary_transmission": 1.5}}}, "primary_transmission"),
    ({"scatter": {"cell": 2}}, "cell"),
    ({"scatter": {}, "detector": {"kind": "photon_counting", "thresholds_keV": [20]}}, "energy-integrating"),
])
def test_bad_scatter_fields_are_refused_naming_them(change, message):
    with pytest.raises(SceneError, match=message) as caught:
        load_scene(water_ball_scene(**change))
    assert "scatter" in str(caught.value) or "detector" in str(caught.value)


def test_scatter_needs_materials_with_a_composition():
    scene = water_ball_scene(scatter={})
    scene["objects"][0]["material"] = "fixed"
    with pytest.raises(SceneError, match="scatter.*'fixed' has no composition"):
        load_scene(scene)


BONE = {"composition": "Ca5(PO4)3OH", "density": 1.92}


def slab_scene(setup: Setup, slab: Slab, spectrum, multiple: bool = False) -> dict:
    from xray_projector.compute.shapes.primitives import box

    vertices, triangles = box(tuple(-h for h in slab.half), slab.half)
    rod, rod_triangles = cylinder_mesh(slab.insert_radius, slab.half[2])
    rod = (np.asarray(rod) + [slab.insert_x, 0.0, 0.0]).tolist()
    scene = cylinder_scene(setup, spectrum, {"cell_px": 1, "multiple": multiple})
    scene["materials"]["bone"] = BONE
    scene["objects"] = [{"name": "slab", "material": "water", "vertices": np.asarray(vertices).tolist(),
                         "triangles": np.asarray(triangles).tolist()},
                        {"name": "insert", "material": "bone", "priority": 1, "vertices": rod, "triangles": rod_triangles}]
    return scene


def slab_primary(setup: Setup, slab: Slab, water: Water, bone: Water, energies, photons, count: int):
    """The expected primary of ``transport_slab``: Lambert-Beer along each pixel-centre ray, water
    over the box chord less the insert's, bone over the insert's."""
    directions, solid_angle = pixel_rays(setup)
    source = np.broadcast_to([0.0, -setup.sid, 0.0], directions.shape)

    enter = box_entry(source, directions, slab.half)
    hit = np.isfinite(enter)
    box_chord = np.zeros(len(directions))
    box_chord[hit] = box_exit(source[hit] + enter[hit, None] * directions[hit], directions[hit], slab.half)
    shifted = source - [slab.insert_x, 0.0, 0.0]
    rod_in, rod_out = cylinder_entry(shifted, directions, slab.insert_radius, slab.half[2])
    rod_chord = np.where(np.isfinite(rod_in), rod_out - rod_in, 0.0)
    energies = np.asarray(energies, float)
    fractions = np.asarray(photons, float) / np.sum(photons)
    mu = [sum(m.mu(k, energies).sum(axis=0) for k in ("photo", "compton", "rayleigh")) for m in (water, bone)]
    line = np.multiply.outer(mu[0], box_chord - rod_chord) + np.multiply.outer(mu[1], rod_chord)
    signal = (fractions * energies) @ np.exp(-line)
    return count * signal.reshape(solid_angle.shape) * solid_angle


def slab_monte_carlo_spr(seeds, first_order: bool):
    """``transport_slab``'s SPR at the centre, its standard error over the runs and its profile
    (400,000 photons a run, 120 kVp), and the runs' mean primary image with its Lambert-Beer truth."""
    setup, slab = Setup(), Slab()
    water, bone = Water(), Water(density=BONE["density"], formula=BONE["composition"])
    energies, photons = spectrum_rows()
    count = 400_000
    runs = [transport_slab(setup, slab, bone, energies, photons, count, seed=seed, first_order=first_order, water=water)
            for seed in seeds]
    primary = slab_primary(setup, slab, water, bone, energies, photons, count)
    reference = [spr_centre_and_profile(run[1], primary) for run in runs]
    centres = [r[0] for r in reference]
    return (np.mean(centres), np.std(centres, ddof=1) / np.sqrt(len(runs)), np.mean([r[1] for r in reference], axis=0),
            np.mean([run[0] for run in runs], axis=0), primary)


def slab_estimate_spr(multiple: bool):
    """The estimate's SPR at the centre and its profile for the slab with the bone rod (1-pixel cells)."""
    scene = load_scene(slab_scene(Setup(), Slab(), {"csv": SPECTRUM}, multiple), base_dir=".")
    out = render(scene, outputs=("intensity",))
    scatter = out["scatter"][0].astype(np.float64)
    return spr_centre_and_profile(scatter, out["intensity"][0] - scatter)


def test_first_order_scatter_of_a_water_slab_with_a_bone_insert():
    """A 200 mm water slab (300 x 300 mm across) with a 40 mm bone rod through its centre, 120 kVp,
    against the Monte Carlo's first order by delta tracking (3 runs of 400,000 photons); the
    unscattered Monte Carlo image checks the reference's slab geometry against Lambert-Beer."""
    mc_centre, mc_sigma, mc_profile, mc_primary, primary = slab_monte_carlo_spr((21, 22, 23), first_order=True)
    assert mc_primary[BAND].sum() == pytest.approx(primary[BAND].sum(), rel=0.05)  # a few thousand photons
    centre, profile = slab_estimate_spr(multiple=False)
    print(f"slab with bone: SPR centre {centre:.3f}, Monte Carlo {mc_centre:.3f} +- {mc_sigma:.3f}; "
          f"profile {np.round(profile, 3)} against {np.round(mc_profile, 3)}")
    tolerance = centre_tolerance(mc_centre, mc_sigma)
    assert abs(centre / mc_centre - 1) < tolerance
    assert abs(2 * centre / mc_centre - 1) > tolerance and abs(0.5 * centre / mc_centre - 1) > tolerance
    inside = mc_profile > 0.1
    assert np.all(np.abs(profile[inside] / mc_profile[inside] - 1) < SLAB_TOLERANCE_PROFILE)


# The estimate against the float64 volume integral of first-order scatter (tests/scatter_integral.py):
# its model error. Measured (docs/physics.md): at 1-pixel cells within 1 % at the centre and 2 % at
# single pixels, but +4 to +5 % where the rays cross the cylinder's end face (rows 4, 44) or the slab's
# side face (column 4), the body between the cells' rays interpolated; at the default cells (2 pixels
# here) within 1.3 % at the centre and 3 % at the pixels (before each cell emitted from its centre
# ray: +10 % and up to +17 % on the cylinder); the integral's 4 mm voxels move it by 1 %.
TOLERANCE_INTEGRAL = MODEL_ERROR
TOLERANCE_INTEGRAL_PIXEL = 0.06
# (column, row): the central 8 x 8 pixels' every other one (summed), then single pixels: rays
# through the cylinder's end face (row 4), near its sides (columns 14 and 50), beside it (column 4)
INTEGRAL_CENTRE = [(c, r) for r in range(20, 28, 2) for c in range(28, 36, 2)]
INTEGRAL_PIXELS = [(32, 4), (32, 44), (14, 24), (50, 30), (4, 24)]


def integral_case(body: str):
    """(scene dict, integral pieces, box) of the cylinder, the 600 mm long cylinder (no end faces in
    the beam), the water slab or the slab with bone; 1-pixel cells."""
    from scatter_integral import box_piece, cylinder_piece, slab_pieces

    setup, slab = Setup(half_height=300.0 if body == "long cylinder" else Setup.half_height), Slab()
    if body in ("cylinder", "long cylinder"):
        half = [setup.radius, setup.radius, setup.half_height]
        return (cylinder_scene(setup, 60.0, {"cell_px": 1, "multiple": False}),
                [cylinder_piece(setup.radius, setup.half_height)], [[-h for h in half], half])
    scene = slab_scene(setup, slab, 60.0)
    pieces = slab_pieces(slab, BONE["composition"], BONE["density"])
    if body == "water slab":
        scene["objects"], pieces = scene["objects"][:1], pieces[:1]
    return scene, pieces, [[-h for h in slab.half], list(slab.half)]


@pytest.mark.parametrize("body, cell", [("cylinder", 1), ("water slab", 1), ("slab with bone", 1), ("cylinder", None),
                                        ("long cylinder", None), ("slab with bone", None)])
def test_first_order_scatter_equals_the_volume_integral(body, cell):
    """At 60 keV, 1-pixel cells (``cell`` 1) and the default cells (None: 2 pixels, 32 x 24 of
    them): the estimate's scatter over the primary against the float64 volume integral's (exact
    chords before and after each 4 mm voxel, xraylib's cross sections on 16 times finer angular
    tables), summed over the centre and at single pixels."""
    from scatter_integral import first_order_spr

    scene, pieces, box = integral_case(body)
    scene["scatter"] = {"multiple": False, **({"cell_px": cell} if cell else {})}
    pixels = INTEGRAL_CENTRE + INTEGRAL_PIXELS
    truth, truth_primary = first_order_spr(Setup(), pieces, box, [60.0], [1.0], pixels, voxel_mm=4.0)
    out = render(load_scene(scene, base_dir="."), outputs=("intensity",))
    columns, rows = np.asarray(pixels).T
    scatter = out["scatter"][0].astype(np.float64)[rows, columns]
    primary = out["intensity"][0][rows, columns] - scatter
    # per flat-field photon of 60 keV; the cylinder's mesh is a 256-sided prism
    np.testing.assert_allclose(primary, truth_primary / 60.0, rtol=2e-3)
    ratio = (scatter / primary) / (truth / truth_primary)
    centre = len(INTEGRAL_CENTRE)
    centre_ratio = scatter[:centre].sum() / primary[:centre].sum() / (truth[:centre].sum() / truth_primary[:centre].sum())
    print(f"{body}, cells {cell or 'default'}: estimate over the integral, centre {centre_ratio:.4f}, "
          f"pixels {np.round(ratio[centre:], 4)}")
    assert abs(centre_ratio - 1) < TOLERANCE_INTEGRAL
    assert np.all(np.abs(ratio[centre:] - 1) < TOLERANCE_INTEGRAL_PIXEL)


def test_all_orders_of_scatter_of_a_water_slab_with_a_bone_insert():
    """The slab with the bone rod against every order of the Monte Carlo (3 runs of 400,000
    photons), held as the cylinder is; the first order alone is less than half of it."""
    mc_centre, mc_sigma, mc_profile, _, _ = slab_monte_carlo_spr((41, 42, 43), first_order=False)
    centre, profile = slab_estimate_spr(multiple=True)
    first_only, _ = slab_estimate_spr(multiple=False)
    assert_all_orders_agree("slab with bone", (centre, first_only, profile), (mc_centre, mc_sigma, mc_profile))


def mesh_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Volume of a closed, outward-wound triangle mesh (divergence theorem)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0


THIN_BALL = Setup(detector=(297, 231), pixel_mm=1.0)


def thin_ball(scatter: dict) -> tuple[dict, float, list]:
    """A ball of dilute water (density 0.01) at the isocentre of ``THIN_BALL``, 60 keV, with the
    ``scatter`` settings: the scene, the ball's volume and water's (Z, mass fraction * density) 1/mm
    per cm^2/g of xraylib's cross sections."""
    import xraylib

    from xray_projector.compute.shapes.primitives import uv_sphere

    density = 0.01
    vertices, triangles = uv_sphere(radius=5.0, n_theta=24, n_phi=48)
    scene = water_ball_scene(spectrum=60.0, scatter=scatter)
    scene["materials"]["water"]["density"] = density
    scene["objects"][0].update(vertices=vertices.tolist(), triangles=triangles.tolist())
    scene["geometry"].update(detector=list(THIN_BALL.detector), pixel_size=[THIN_BALL.pixel_mm] * 2,
                             matrices=[setup_matrix(THIN_BALL)])
    parsed = xraylib.CompoundParser("H2O")
    per_mm = [(z, density * w / 10.0) for z, w in zip(parsed["Elements"], parsed["massFractions"])]
    return scene, mesh_volume(np.asarray(vertices, float), np.asarray(triangles)), per_mm


def test_single_scatter_of_an_optically_thin_ball_equals_the_closed_form():
    """A ball of dilute water (density 0.01, attenuation along any path below 0.3 %) at the
    isocentre: each receiving pixel gets V (sdd / sid)^2 (dmu/dOmega_Compton(theta) E'/E +
    dmu/dOmega_Rayleigh(theta)) cos / r^2 per flat-field photon, xraylib's DCS_Compt and DCS_Rayl
    at the receiver's angle. The ball sits inside one cell (33 pixels of 1 mm), so the cell's one
    ray stands for it; a wrong solid angle, magnification or cross-section unit fails by far more
    than the 1 % allowed."""
    import xraylib

    setup = THIN_BALL
    scene, volume, per_mm = thin_ball({"cell_px": 33, "multiple": False})
    scatter = render(load_scene(scene), outputs=("intensity",))["scatter"][0]
    width, height = setup.detector
    for row, column in ((115, 214), (115, 280), (16, 148), (49, 247)):  # cell centres off the ball's own cell
        # from the ball's centre (the origin) to the pixel's centre on the plane y = sdd - sid
        offset = np.array([column + 0.5 - width / 2, 0.0, -(row + 0.5 - height / 2)]) * setup.pixel_mm
        offset[1] = setup.sdd - setup.sid
        r = np.linalg.norm(offset)
        cos = offset[1] / r
        theta, scattered = np.arccos(cos), 60.0 / (1.0 + 60.0 / 510.99895 * (1.0 - cos))
        dmu = sum(k * (xraylib.DCS_Compt(z, 60.0, theta) * scattered / 60.0 + xraylib.DCS_Rayl(z, 60.0, theta))
                  for z, k in per_mm)
        expected = volume * (setup.sdd / setup.sid) ** 2 * dmu * setup.pixel_mm**2 * cos / r**2
        assert scatter[row, column] == pytest.approx(expected, rel=0.01)
