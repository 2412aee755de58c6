"""Render settings as plain values in millimetres and degrees.

``scene_settings(scene, **overrides)`` reads ``scene.xray`` (the add-on's
properties) converting Blender units to mm with the scene's unit scale; when
the add-on is not registered (``bpy`` from PyPI without enabling it) the
defaults below apply. Keyword overrides use the field names and mm/degrees.
``object_settings(ob)`` does the same for ``ob.xray``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..compute.errors import XrayError
from . import materials

GEOMETRIES = ("CIRCULAR", "CAMERA")
TIME_MODES = ("CURRENT", "SWEEP", "EVERY_FRAME")
OUTPUTS = ("line_integral", "intensity", "path_length")
NAMINGS = ("VIEWS", "FRAME_FOLDERS")
SAMPLINGS = ("TOLERANCE", "BLENDER")


class SettingsError(XrayError, ValueError):
    """A setting out of range; the message names it."""


@dataclass
class ObjectSettings:
    include: bool = True
    material: str = materials.DEFAULT
    custom_mu: float = 0.01916  # 1/mm
    custom_name: str = ""
    use_density_override: bool = False
    density: float = 1.0  # g/cm^3
    priority: int = 0


@dataclass
class Settings:
    geometry: str = "CIRCULAR"
    sid: float = 800.0  # mm
    sdd: float = 1200.0  # mm
    detector: tuple = (640, 480)  # (W, H) pixels
    pixel_size: tuple = (0.75, 0.75)  # mm
    principal_point: tuple = (0.0, 0.0)  # pixels
    views: int = 360
    arc: float = 360.0  # degrees
    start_angle: float = 0.0  # degrees
    isocenter: object = None  # bpy Object or None (world origin)
    camera: object = None  # bpy Object or None (scene camera)
    time_mode: str = "CURRENT"
    frame_range: tuple | None = None  # (start, end) frames (floats allowed), None: the scene's
    frame_step: int = 1
    outputs: tuple = ("line_integral",)
    i0: float = 1.0
    sampling: str = "TOLERANCE"
    tolerance: float = 0.0  # mm; 0: automatic (a tenth of a detector pixel at the isocentre)
    output_dir: str = "//xray/"
    file_naming: str = "VIEWS"
    overwrite: bool = False
    previews: bool = True
    write_files: bool = True
    device: str | None = None  # compute.device spec; None: preferences, environment, default rule
    strategy: str = "local"
    # imaging (addon/imaging.py turns these into scene-file fields); the defaults add none
    imaging: str = "MONOCHROMATIC"  # or "DETECTOR": spectrum, detector model, optional noise
    spectrum_source: str = "MONOCHROMATIC"  # or "CSV", "TUBE"
    energy_kev: float = 70.0
    spectrum_csv: str = ""  # path; // is the .blend file's folder
    bin_width_kev: float = 1.0
    tube_kvp: float = 120.0
    tube_anode_angle: float = 12.0  # degrees
    tube_filter_al: float = 2.5  # mm
    tube_filter_cu: float = 0.0  # mm
    detector_kind: str = "ENERGY_INTEGRATING"  # or "PHOTON_COUNTING"
    thresholds_kev: object = "20, 50"  # keV: "a, b, ..." or a sequence of numbers; photon counting only
    detector_efficiency: float = 1.0
    psf_sigma: float = 0.0  # pixels
    use_noise: bool = False
    n0: float = 1e5  # photons per pixel of the unattenuated beam
    seed: int = 0
    electronic_noise: float = 0.0  # counts
    rays_per_pixel: int = 1
    use_focal_spot: bool = False
    focal_spot_size: tuple = (0.8, 0.8)  # mm along u and v: full width (uniform) or FWHM (Gaussian)
    focal_spot_shape: str = "UNIFORM"  # or "GAUSSIAN"
    focal_spot_samples: int = 3
    mm_per_unit: float = 1000.0  # scene unit scale * 1000
    extra: dict = field(default_factory=dict)

    def replace(self, **changes) -> "Settings":
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise SettingsError(f"unknown setting(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return dataclasses.replace(self, **changes)

    def check(self) -> "Settings":
        """Raise ``SettingsError`` for values the engine would refuse."""
        if self.geometry not in GEOMETRIES:
            raise SettingsError(f"geometry must be one of {', '.join(GEOMETRIES)}, found {self.geometry!r}")
        if self.time_mode not in TIME_MODES:
            raise SettingsError(f"time mode must be one of {', '.join(TIME_MODES)}, found {self.time_mode!r}")
        if not (self.sid > 0 and self.sdd > 0):
            raise SettingsError(f"SID and SDD must be positive, found SID {self.sid:g} mm, SDD {self.sdd:g} mm")
        if self.geometry == "CIRCULAR" and not self.sid < self.sdd:
            raise SettingsError(
                f"SID ({self.sid:g} mm) must be less than SDD ({self.sdd:g} mm): the isocenter lies between "
                "source and detector"
            )
        if int(self.views) < 1:
            raise SettingsError(f"views must be at least 1, found {self.views}")
        if min(self.detector) < 1:
            raise SettingsError(f"the detector needs at least 1x1 pixels, found {self.detector[0]}x{self.detector[1]}")
        if min(self.pixel_size) <= 0:
            raise SettingsError(f"pixel size must be positive, found {self.pixel_size[0]:g} x {self.pixel_size[1]:g} mm")
        bad = [o for o in self.outputs if o not in OUTPUTS]
        if bad:
            raise SettingsError(f"unknown output {bad[0]!r} (known: {', '.join(OUTPUTS)})")
        if not self.outputs:
            raise SettingsError("no output quantity is selected (line integral, intensity or path lengths)")
        if self.i0 <= 0:
            raise SettingsError(f"I0 must be positive, found {self.i0:g}")
        if self.tolerance < 0:
            raise SettingsError(f"the sampling tolerance must not be negative, found {self.tolerance:g} mm")
        if self.file_naming not in NAMINGS:
            raise SettingsError(f"file naming must be one of {', '.join(NAMINGS)}, found {self.file_naming!r}")
        if self.sampling not in SAMPLINGS:
            raise SettingsError(f"sampling must be one of {', '.join(SAMPLINGS)}, found {self.sampling!r}")
        if self.frame_range is not None:
            a, b = self.frame_range
            if b < a:
                raise SettingsError(f"the frame range {a}:{b} ends before it starts")
        if int(self.frame_step) < 1:
            raise SettingsError(f"the frame step must be at least 1, found {self.frame_step}")
        from .imaging import check_imaging

        check_imaging(self)
        return self


def mm_per_unit(scene) -> float:
    """Millimetres per Blender unit: the scene's unit scale times 1000."""
    scale = float(getattr(scene.unit_settings, "scale_length", 1.0) or 1.0)
    return _f(scale, 1000.0)


def _f(value: float, scale: float = 1.0) -> float:
    """A float property (stored as float32) times ``scale``, rounded to float32's 7 digits.

    So 0.8 m shows as 800.0 mm, not 800.0000119, and a 360 degree arc stays a full circle.
    """
    return float(f"{float(value) * scale:.7g}")


def _deg(radians: float) -> float:
    import math

    return _f(math.degrees(radians))


def scene_settings(scene, **overrides) -> Settings:
    """The settings of ``scene`` (its ``xray`` properties or the defaults), then ``overrides``."""
    mm = mm_per_unit(scene)
    values: dict = {"mm_per_unit": mm, "frame_step": int(scene.frame_step)}
    props = getattr(scene, "xray", None)
    if props is not None:
        outputs = tuple(
            name for name, on in (
                ("line_integral", props.output_line_integral),
                ("intensity", props.output_intensity),
                ("path_length", props.output_path_length),
            ) if on
        )
        values.update(
            geometry=props.geometry,
            sid=_f(props.sid, mm),
            sdd=_f(props.sdd, mm),
            detector=(int(props.detector_width), int(props.detector_height)),
            pixel_size=(_f(props.pixel_size[0], mm), _f(props.pixel_size[1], mm)),
            principal_point=(_f(props.principal_point[0]), _f(props.principal_point[1])),
            views=int(props.views),
            arc=_deg(props.arc),
            start_angle=_deg(props.start_angle),
            isocenter=props.isocenter,
            camera=props.camera,
            time_mode=props.time_mode,
            frame_range=(_f(props.frame_start), _f(props.frame_end)) if props.use_frame_range else None,
            outputs=outputs,
            i0=_f(props.i0),
            sampling=props.sampling,
            tolerance=_f(props.tolerance, mm),
            output_dir=props.output_dir,
            file_naming=props.file_naming,
            overwrite=bool(props.overwrite),
            previews=bool(props.previews),
            write_files=bool(props.write_files),
            **_imaging_values(props, mm),
        )
    settings = Settings(**values)
    if settings.device is None:
        settings.device = preferred_device()
    return settings.replace(**overrides) if overrides else settings


def _imaging_values(props, mm: float) -> dict:
    """The imaging properties as plain values (keV, mm, degrees, pixels)."""
    return dict(
        imaging=props.imaging,
        spectrum_source=props.spectrum_source,
        energy_kev=_f(props.energy_kev),
        spectrum_csv=str(props.spectrum_csv),
        bin_width_kev=_f(props.bin_width_kev),
        tube_kvp=_f(props.tube_kvp),
        tube_anode_angle=_deg(props.tube_anode_angle),
        tube_filter_al=_f(props.tube_filter_al),
        tube_filter_cu=_f(props.tube_filter_cu),
        detector_kind=props.detector_kind,
        thresholds_kev=str(props.thresholds_kev),  # parsed by check(), so a typo is a report, not a crash here
        detector_efficiency=_f(props.detector_efficiency),
        psf_sigma=_f(props.psf_sigma),
        use_noise=bool(props.use_noise),
        n0=_f(props.n0),
        seed=int(props.seed),
        electronic_noise=_f(props.electronic_noise),
        rays_per_pixel=int(props.rays_per_pixel),
        use_focal_spot=bool(props.use_focal_spot),
        focal_spot_size=(_f(props.focal_spot_size[0], mm), _f(props.focal_spot_size[1], mm)),
        focal_spot_shape=props.focal_spot_shape,
        focal_spot_samples=int(props.focal_spot_samples),
    )


def preferred_device() -> str | None:
    """The device chosen in the add-on preferences, or None (automatic)."""
    try:
        from .preferences import device_from_preferences
    except ImportError:
        return None
    return device_from_preferences()


def object_settings(ob) -> ObjectSettings:
    props = getattr(ob, "xray", None)
    if props is None:
        return ObjectSettings()
    return ObjectSettings(
        include=bool(props.include),
        material=props.material,
        custom_mu=_f(props.custom_mu),
        custom_name=str(props.custom_name),
        use_density_override=bool(props.use_density_override),
        density=_f(props.density),
        priority=int(props.priority),
    )
