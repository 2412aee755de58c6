"""Projections as one multi-frame DICOM X-Ray Angiographic (XA) file (pydicom, an optional
dependency: ``pip install pydicom``); docs/scene-format.md, "DICOM".

Standard tags carry the acquisition geometry as DICOM defines it: Distance Source to Detector
and to Patient (the isocentre: the world origin's depth along the central ray), Imager Pixel
Spacing (row spacing, column spacing), the positioner's primary angle with one per-frame value
in Positioner Primary Angle Increment (circular and helical sweeps), Frame Time. The full 3x4
matrices, the view times and view indices are in a private block of group 0009 (creator
``PRIVATE_CREATOR``, elements ``PRIVATE_ELEMENTS``), float64, so a reader gets the exact
geometry back. Pixels are unsigned 16-bit with a linear Rescale Slope/Intercept spanning the
frames' range: a value comes back within half a slope.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from ..._version import __version__
from ..errors import OutputError
from ..geometry import Geometry, detector_frame
from .files import atomic_write
from .output import GEOMETRY_CONVENTIONS, read_exr

XA_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.12.1"  # X-Ray Angiographic Image Storage
EXPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2.1"
PRIVATE_GROUP = 0x0009
PRIVATE_CREATOR = "XRAY_PROJECTOR 1"
# element offset in the private block -> (VR, meaning)
PRIVATE_ELEMENTS = {
    0x00: ("OD", "projection matrices, 12 float64 per frame, row-major: P maps world (x, y, z, 1) in mm to "
                 "(u w, v w, w), pixel column u and row v 0-based at pixel centres, row 0 the first row"),
    0x01: ("OD", "view times (scene time of each frame), float64"),
    0x02: ("OD", "scene view index of each frame, float64"),
    0x03: ("LO", "the output stored as pixels (line_integral, intensity, ...)"),
    0x04: ("LT", "the conventions of the matrices, as geometry.json states them"),
}
STORED_MAX = 65535
# Pixel Intensity Relationship (0028,1040) and its sign (0028,1041): +1 when a larger value means
# more x-rays, -1 when less; a line integral is the log of the attenuation
INTENSITY_RELATIONSHIP = {"line_integral": ("LOG", -1), "cosine_weighted": ("LOG", -1), "intensity": ("LIN", 1),
                          "counts": ("LIN", 1)}


def require_pydicom():
    """The pydicom module, or the one-line OutputError saying what to install (callers that write
    DICOM after long work ask first)."""
    try:
        import pydicom
    except ImportError:
        raise OutputError("DICOM output needs pydicom (pip install pydicom==3.0.2)") from None
    return pydicom


def decimal(value: float) -> float:
    """``value`` to 10 significant digits: its shortest form fits DICOM's 16-character decimal strings."""
    return float(f"{float(value):.10g}")


def quantise(frames: np.ndarray) -> tuple[np.ndarray, float, float]:
    """uint16 frames and the (slope, intercept), as written, that give ``stored * slope + intercept`` back."""
    frames = np.asarray(frames, dtype=np.float64)
    if not np.all(np.isfinite(frames)):
        raise OutputError("DICOM output: the images hold NaN or infinite values")
    low = decimal(min(0.0, float(frames.min())))
    span = float(frames.max()) - low
    slope = decimal(span / STORED_MAX) if span > 0 else 1.0
    return np.clip(np.round((frames - low) / slope), 0, STORED_MAX).astype(np.uint16), slope, low


def geometry_tags(geometry, views) -> dict:
    """The standard geometry tags of the frames ``views`` (keyword -> value)."""
    frames = [detector_frame(geometry.matrices[v], geometry.pixel_size) for v in views]
    first = frames[0]
    tags = {
        "DistanceSourceToDetector": decimal(first["sdd"]),
        "DistanceSourceToPatient": decimal(-first["source"] @ first["normal"]),
        "ImagerPixelSpacing": [decimal(geometry.pixel_size[1]), decimal(geometry.pixel_size[0])],
        "RadiationSetting": "GR",
    }
    if geometry.angles is not None:
        angles = np.array([float(geometry.angles[v]) for v in views])
        tags["PositionerPrimaryAngle"] = decimal((angles[0] + 180.0) % 360.0 - 180.0)  # DICOM's -180 to 180
        tags["PositionerSecondaryAngle"] = 0.0
        tags["PositionerPrimaryAngleIncrement"] = [decimal(a) for a in angles - angles[0]]  # frame k from frame 0
        tags["PositionerSecondaryAngleIncrement"] = [0.0] * len(angles)
        tags["PositionerMotion"] = "DYNAMIC" if np.ptp(angles) > 0 else "STATIC"
    return tags


def dicom_dataset(geometry, images: np.ndarray, views, output: str = "line_integral", frame_time_ms: float = 100.0,
                  scene_views=None):
    """A pydicom ``FileDataset`` of ``images`` (frames, H, W), frame ``k`` being view ``views[k]`` of
    ``geometry``, recorded as scene view ``scene_views[k]`` (default ``views[k]``)."""
    pydicom = require_pydicom()
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import generate_uid

    images = np.asarray(images)
    if images.ndim != 3 or images.shape[1:] != (geometry.height, geometry.width) or len(images) != len(views):
        raise OutputError(f"DICOM output: {len(views)} frames of {geometry.height} x {geometry.width} expected, "
                          f"found an array of shape {images.shape}")
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = XA_SOP_CLASS
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = EXPLICIT_VR_LITTLE_ENDIAN
    ds = FileDataset(None, {}, file_meta=meta, preamble=b"\0" * 128)
    now = datetime.datetime.now(datetime.timezone.utc)
    ds.SOPClassUID, ds.SOPInstanceUID = XA_SOP_CLASS, meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = generate_uid(), generate_uid()
    ds.Modality, ds.ImageType = "XA", ["DERIVED", "PRIMARY", "SINGLE PLANE"]
    ds.Manufacturer, ds.SoftwareVersions = "xray_projector", __version__
    ds.PatientName, ds.PatientID, ds.SeriesNumber, ds.InstanceNumber = "phantom", "xray_projector", 1, 1
    ds.ContentDate, ds.ContentTime = now.strftime("%Y%m%d"), now.strftime("%H%M%S")
    ds.StudyDate, ds.StudyTime = ds.ContentDate, ds.ContentTime
    for keyword, value in geometry_tags(geometry, views).items():
        setattr(ds, keyword, value)
    ds.NumberOfFrames = len(views)
    ds.FrameIncrementPointer = pydicom.tag.Tag("FrameTime")
    ds.FrameTime = float(frame_time_ms)
    stored, slope, intercept = quantise(images)
    ds.Rows, ds.Columns = geometry.height, geometry.width
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.RescaleSlope, ds.RescaleIntercept, ds.RescaleType = slope, intercept, "US"
    relationship, sign = INTENSITY_RELATIONSHIP.get(output, ("LIN", 1))
    ds.PixelIntensityRelationship, ds.PixelIntensityRelationshipSign = relationship, sign
    ds.PixelData = stored.astype("<u2").tobytes()
    _private_block(ds, geometry, views, output, views if scene_views is None else scene_views)
    return ds


def _private_block(ds, geometry, views, output: str, scene_views) -> None:
    block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR, create=True)
    matrices = np.asarray([geometry.matrices[v] for v in views], dtype="<f8")
    values = {0x00: matrices.tobytes(), 0x01: np.asarray([geometry.times[v] for v in views], dtype="<f8").tobytes(),
              0x02: np.asarray(scene_views, dtype="<f8").tobytes(), 0x03: output, 0x04: json.dumps(GEOMETRY_CONVENTIONS)}
    for offset, (vr, _) in PRIVATE_ELEMENTS.items():
        block.add_new(offset, vr, values[offset])


def write_dicom(path, geometry, images, views=None, output: str = "line_integral", frame_time_ms: float = 100.0,
                overwrite: bool = False, scene_views=None) -> Path:
    """Write ``images`` (frames, H, W) of ``views`` (default every view) as one XA file, atomically."""
    views = list(range(geometry.views)) if views is None else [int(v) for v in views]
    ds = dicom_dataset(geometry, images, views, output, frame_time_ms, scene_views)

    def write(temp: Path) -> None:
        ds.save_as(temp, enforce_file_format=True)

    return atomic_write(path, write, overwrite)


def render_folder_frames(folder, channel: str) -> tuple[Geometry, np.ndarray, list[int]]:
    """A finished render folder's geometry (from geometry.json), the frames of one EXR channel and
    their view indices."""
    folder = Path(folder)
    try:
        document = json.loads((folder / "geometry.json").read_text(encoding="utf-8"))
        if document.get("detector_shape", "flat") != "flat":  # its tags and matrices would claim a flat one
            raise OutputError(f"{folder}: DICOM output is for flat detectors; this render's detector is "
                              f"{document['detector_shape']}")
        entries = document["views"]
        geometry = Geometry(np.array([entry["matrix"] for entry in entries]), tuple(document["detector"]),
                            tuple(document["pixel_size"]), np.array([entry["time"] for entry in entries]),
                            None if any(entry["angle"] is None for entry in entries) else
                            np.array([entry["angle"] for entry in entries]))
        files = [entry["file"] for entry in entries]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise OutputError(f"{folder}: not a finished render folder (its geometry.json cannot be read: {exc})") from None
    frames = []
    for name in files:
        channels, _ = read_exr(folder / name)
        if channel not in channels:
            raise OutputError(f"{folder / name} has no channel {channel!r} (it has {', '.join(sorted(channels))})")
        frames.append(channels[channel])
    return geometry, np.stack(frames), [int(entry["index"]) for entry in entries]


def read_private_geometry(ds) -> dict:
    """The private block of a file this module wrote: matrices (frames, 3, 4), times, views, output."""
    block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR)
    frames = int(ds.NumberOfFrames)
    return {"matrices": np.frombuffer(block[0x00].value, dtype="<f8").reshape(frames, 3, 4),
            "times": np.frombuffer(block[0x01].value, dtype="<f8"),
            "views": np.frombuffer(block[0x02].value, dtype="<f8").astype(int),
            "output": str(block[0x03].value), "conventions": str(block[0x04].value)}
