"""Render settings as plain values in millimetres and degrees.

``scene_settings(scene, **overrides)`` reads ``scene.xray`` (the add-on's
properties; lengths are held in mm whatever the scene's unit scale, which
only converts object coordinates, ``mm_per_unit``); when
the add-on is not registered (``bpy`` from PyPI without enabling it) the
defaults below apply. Keyword overrides use the field names and mm/degrees.
``object_settings(ob)`` does the same for ``ob.xray``, ``material_settings(material)``
for a Blender material's ``material.xray``.

The dataclass defaults below are the one declaration of each setting's default:
``addon.properties`` takes the properties' defaults from them (``property_defaults``)
through ``addon.setting_table``, which also names each setting's property, its
conversion (radians) and where the scene file keeps it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..compute.checks import whole_number
from ..compute.errors import OutputError
from ..compute.io.dicom import require_pydicom
from ..compute.loading import MAX_EXPOSURE_SAMPLES
from ..compute.physics.scatter import GEOMETRIC_PRIMARY_TRANSMISSION, SCATTER_FIELDS
from . import material_presets, setting_table
from .errors import SettingsError
from .imaging import check_imaging
from .setting_table import OUTPUTS, float7

GEOMETRIES = ("CIRCULAR", "CAMERA", "HELICAL", "CONE_VEC", "RTK")
# the geometries that turn about the isocenter with SID and SDD; those of a file bring their own views
TRAJECTORIES = ("CIRCULAR", "HELICAL")
FILE_GEOMETRIES = ("CONE_VEC", "RTK")
TIME_MODES = ("CURRENT", "SWEEP", "EVERY_FRAME")
NAMINGS = ("VIEWS", "FRAME_FOLDERS")
SAMPLINGS = ("TOLERANCE", "BLENDER")


@dataclass
class MaterialSettings:
    """The X-ray material of a Blender material (``material.xray``), and of an object that overrides its."""

    material: str = material_presets.DEFAULT
    custom_mu: float = 0.01916  # 1/mm
    custom_name: str = ""
    use_density_override: bool = False
    density: float = 1.0  # g/cm^3


@dataclass
class ObjectSettings(MaterialSettings):
    include: bool = True
    # on: the material fields above for the whole object; off: its Blender materials' X-ray settings
    use_object_material: bool = False
    priority: int = 0
    # an Empty with a file here is a CT volume (addon.extract): .npy, NIfTI or a DICOM series folder
    volume_file: str = ""
    volume_unit: str = "hu"  # the engine's names: "hu" (water and air) or "mu" (1/mm of the material above)
    volume_voxel_size: tuple = (1.0, 1.0, 1.0)  # mm, .npy files only (NIfTI and DICOM carry their own)
    volume_air: bool = True  # HU -1000 is air (else vacuum)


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
    detector_shape: str = "flat"  # or "cylindrical" (circular and helical geometries; the engine's names)
    detector_radius: float = 0.0  # mm, cylindrical only; 0: the SDD (the cylinder's axis through the source)
    helical_feed: str = "PITCH"  # or "TABLE_FEED": how the helix's rise per turn is given
    pitch: float = 1.0  # table feed per turn over the detector's height at the isocentre
    table_feed: float = 10.0  # mm per turn
    start_z: float = 0.0  # mm: the source's height at the first view
    cone_vec_file: str = ""  # ASTRA cone_vec rows (.npy or text); // is the .blend file's folder
    cone_vec_unit: float = 1.0  # mm per unit of the vectors
    rtk_file: str = ""  # RTK geometry XML; // is the .blend file's folder
    exposure_time: float = 0.0  # frames each view integrates over, centred on its time (0: no motion blur)
    exposure_auto_samples: bool = True  # the engine's default: one sub-frame per pixel of motion
    exposure_samples: int = 4  # sub-frames when not automatic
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
    write_dicom: bool = False  # projections.dcm in each written folder (compute.io.dicom)
    dicom_channel: str = "line_integral"  # the output it stores
    dicom_frame_time: float = 100.0  # ms
    export_toolkit_geometry: bool = False  # ASTRA, LEAP and RTK geometry files (compute.reconstruction.toolkits)
    device: str | None = None  # compute.opencl.device spec; None: preferences, environment, default rule
    strategy: str = "auto"  # compute.opencl.device.rasterize_strategy picks per device
    # imaging (addon/imaging.py turns these into scene-file fields); the defaults add none
    imaging: str = "MONOCHROMATIC"  # or "DETECTOR": spectrum, detector model, optional noise
    spectrum_source: str = "MONOCHROMATIC"  # or "CSV", "TUBE"
    energy_kev: float = 70.0
    spectrum_csv: str = ""  # path; // is the .blend file's folder
    spectrum_lines: bool = False  # the CSV rows as lines at their exact energies, not a continuum binned
    bin_width_kev: float = 1.0
    tube_kvp: float = 120.0
    tube_anode_angle: float = 12.0  # degrees
    tube_filter_al: float = 2.5  # mm
    tube_filter_cu: float = 0.0  # mm
    tube_cathode_side: str = "NONE"  # the heel effect's direction on the detector: "+U", "-U", "+V", "-V"
    detector_kind: str = "ENERGY_INTEGRATING"  # or "PHOTON_COUNTING"
    thresholds_kev: object = "20, 50"  # keV: "a, b, ..." or a sequence of numbers; photon counting only
    detector_efficiency: float = 1.0
    psf_sigma: float = 0.0  # pixels
    use_noise: bool = False
    n0: float = 1e5  # photons per pixel of the unattenuated beam
    seed: int = 0
    electronic_noise: float = 0.0  # counts
    inverse_square: bool = False  # with noise: the beam falls off as cos^3 across the detector
    use_scatter: bool = False  # the engine's scatter estimate (first order and multiple), added before noise
    scatter_auto_cells: bool = True  # the engine's coarse cells: at most 32 along the detector's longer side
    scatter_cell_px: int = 16  # pixels a side of a coarse cell when not automatic
    scatter_multiple: bool = SCATTER_FIELDS["multiple"].default  # second and higher orders besides the first
    use_scatter_grid: bool = False  # an anti-scatter grid
    grid_ratio: float = 10.0  # strip height over interspace width
    grid_lines_per_cm: float = 40.0
    grid_primary_transmission: float = GEOMETRIC_PRIMARY_TRANSMISSION  # the engine's default, opaque strips
    grid_penetrable: bool = False  # strips of grid_strip_um that photons penetrate (the primary's share follows)
    grid_strip_um: float = 30.0  # a typical lead grid's strips (20-50 um)
    grid_strip_material: str = "LEAD"  # imaging.GRID_STRIP_MATERIALS
    grid_interspace: str = "AIR"  # imaging.GRID_INTERSPACES
    rays_per_pixel: int = 1
    use_focal_spot: bool = False
    focal_spot_size: tuple = (0.8, 0.8)  # mm along u and v: full width (uniform) or FWHM (Gaussian)
    focal_spot_shape: str = "UNIFORM"  # or "GAUSSIAN"
    focal_spot_samples: int = 3  # n x n source positions when not automatic
    # the compute engine's default ("samples": "auto"): the fewest strips that converge the penumbra
    focal_spot_auto_samples: bool = True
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
        if self.geometry in TRAJECTORIES and not self.sid < self.sdd:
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
        self._check_detector_shape()
        self._check_exposure()
        self._check_files_of_a_render()
        check_imaging(self)
        return self

    def _check_detector_shape(self) -> None:
        if self.geometry not in TRAJECTORIES or self.detector_shape == "flat":
            return
        if self.isocenter is not None or self.time_mode == "EVERY_FRAME":
            # those are written as matrices, which know no curved detector
            raise SettingsError('a cylindrical detector (Geometry panel, "Detector Shape") turns about the world '
                                'origin: clear "Isocenter" and use a Time other than Every Frame')

    def _check_exposure(self) -> None:
        if not (math.isfinite(self.exposure_time) and self.exposure_time >= 0):
            raise SettingsError(f"the exposure time must be 0 or more frames, found {self.exposure_time:g}")
        if self.exposure_time > 0 and not self.exposure_auto_samples:
            whole_number(self.exposure_samples, "exposure samples", minimum=1, maximum=MAX_EXPOSURE_SAMPLES,
                         error=SettingsError)

    def _check_files_of_a_render(self) -> None:
        """DICOM and toolkit files are made from the written folder."""
        wanted = [name for name, on in (("DICOM", self.write_dicom), ("Toolkit Geometry", self.export_toolkit_geometry))
                  if on]
        if wanted and not self.write_files:
            raise SettingsError(f'"{wanted[0]}" (Output panel) is made from the written files: turn "Write Files" on')
        if self.write_dicom and self.dicom_channel not in self.outputs:
            raise SettingsError(f'the DICOM output {self.dicom_channel!r} (Output panel, "DICOM Output") is not a '
                                f"selected quantity (selected: {', '.join(self.outputs)})")
        if self.write_dicom and self.geometry in TRAJECTORIES and self.detector_shape != "flat":
            # compute.io.dicom refuses it too, but only once the sweep has been rendered and written
            raise SettingsError('"DICOM" (Output panel) is for flat detectors: its tags and matrices cannot describe '
                                f'the {self.detector_shape} "Detector Shape" (Geometry panel)')
        if self.write_dicom and not (math.isfinite(self.dicom_frame_time) and self.dicom_frame_time > 0):
            raise SettingsError(f"the DICOM frame time must be a positive number of ms, found {self.dicom_frame_time:g}")
        if self.write_dicom:
            try:  # asked now: the file is written only after the whole sweep
                require_pydicom()
            except OutputError as error:
                raise SettingsError(f'"DICOM" (Output panel): {error}, into the Python that runs Blender') from None


def mm_per_unit(scene) -> float:
    """Millimetres per Blender unit: the scene's unit scale times 1000."""
    scale = float(getattr(scene.unit_settings, "scale_length", 1.0) or 1.0)
    return float7(scale, 1000.0)


def _defaults(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


def property_defaults(cls=None) -> dict:
    """Property name -> default (mm, radians), from the dataclass defaults.

    ``cls``: ``Settings`` (the default) for ``scene.xray``, ``ObjectSettings`` for ``ob.xray``,
    ``MaterialSettings`` for ``material.xray``;
    ``addon.properties`` declares its defaults with these.
    """
    cls = cls or Settings
    rows = {ObjectSettings: setting_table.OBJECT, MaterialSettings: setting_table.MATERIAL}.get(cls, setting_table.SCENE)
    defaults = _defaults(cls)
    found: dict = {}
    for row in rows:
        found.update(setting_table.property_defaults(row, defaults[row.name]))
    return found


def scene_settings(scene, **overrides) -> Settings:
    """The settings of ``scene`` (its ``xray`` properties or the defaults), then ``overrides``."""
    mm = mm_per_unit(scene)
    values: dict = {"mm_per_unit": mm, "frame_step": int(scene.frame_step)}
    props = getattr(scene, "xray", None)
    if props is not None:
        values.update({row.name: setting_table.read(props, row) for row in setting_table.SCENE})
    settings = Settings(**values)
    if settings.device is None:
        settings.device = preferred_device()
    return settings.replace(**overrides) if overrides else settings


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
    values = {row.name: setting_table.read(props, row) for row in setting_table.OBJECT}
    values["use_object_material"] = values["use_object_material"] or _set_before_the_switch(props)
    return ObjectSettings(**values)


def _set_before_the_switch(props) -> bool:
    """Whether a file saved before "Object Material" existed set the object's material (it wins there,
    so such files render as they did)."""
    if props.is_property_set("use_object_material"):
        return False
    return any(props.is_property_set(row.prop) for row in setting_table.MATERIAL)


def material_settings(material) -> MaterialSettings:
    """The X-ray settings of a Blender material (``None``, or no add-on: the defaults)."""
    props = getattr(material, "xray", None)
    if props is None:
        return MaterialSettings()
    return MaterialSettings(**{row.name: setting_table.read(props, row) for row in setting_table.MATERIAL})
