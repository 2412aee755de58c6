"""What reconstruction toolkits need to reconstruct our sweeps, from the projection matrices alone
(docs/scene-format.md, "Geometry for reconstruction toolkits"): ASTRA ``cone_vec`` rows, LEAP's
modular-beam parameters and, for circular and helical sweeps, RTK's geometry XML. ``toolkit_files`` gives them
as file contents; the command line's ``export-geometry`` writes them.
"""

from __future__ import annotations

import io

import numpy as np

from ..errors import SceneError
from ..toolkit_geometry import cone_vec_rows
from .fdk import rtk_geometry_xml

ASTRA_FILE = "astra_cone_vec.txt"
LEAP_FILE = "leap_modular_beam.npz"
RTK_FILE = "rtk_geometry.xml"


def leap_modular_beam(geometry) -> dict:
    """The arguments of LEAP's ``set_modularbeam`` (float32, C-contiguous arrays) for our views.

    LEAP's pixel ``(row i, column j)`` lies at ``moduleCenter + (j - (numCols-1)/2) pixelWidth
    colVector + (i - (numRows-1)/2) pixelHeight rowVector``, its projections indexed
    ``[view, row, column]``: our rows and columns in our order, so ``rowVectors`` point down the
    image (our ``v``) and ``colVectors`` along a row (our ``u``). LEAP has one pixel height for
    every view, so the matrices must give the same ``|v| / |u|`` in all.
    """
    rows = cone_vec_rows(geometry.matrices, geometry.detector, geometry.pixel_size)
    width = np.linalg.norm(rows[:, 6:9], axis=1)
    height = np.linalg.norm(rows[:, 9:12], axis=1)
    uneven = np.flatnonzero(np.abs(height - height[0]) > 1e-6 * height[0])
    if uneven.size:
        raise SceneError(f"LEAP modular beam: view {int(uneven[0])} has pixels {height[uneven[0]]:.9g} mm high, view 0 "
                         f"{height[0]:.9g} mm; LEAP takes one pixel height for every view")
    skew = np.abs(np.einsum("vi,vi->v", rows[:, 6:9], rows[:, 9:12])) / (width * height)
    if skew.max() > 1e-6:
        raise SceneError(f"LEAP modular beam: view {int(np.argmax(skew))}: the detector's rows and columns are not "
                         "perpendicular, which LEAP's modules must be")

    def vectors(values):
        return np.ascontiguousarray(values, dtype=np.float32)

    return {"numAngles": int(geometry.views), "numRows": int(geometry.height), "numCols": int(geometry.width),
            "pixelHeight": float(height[0]), "pixelWidth": float(width[0]),
            "sourcePositions": vectors(rows[:, 0:3]), "moduleCenters": vectors(rows[:, 3:6]),
            "rowVectors": vectors(rows[:, 9:12] / height[:, None]),
            "colVectors": vectors(rows[:, 6:9] / width[:, None])}


def astra_cone_vec_text(geometry) -> str:
    """ASTRA ``cone_vec`` rows in mm (one view a line, 17 digits: they read back exactly), with
    a header saying how to hand ASTRA the projections."""
    rows = cone_vec_rows(geometry.matrices, geometry.detector, geometry.pixel_size)
    buffer = io.StringIO()
    np.savetxt(buffer, rows, fmt="%.17g", header=(
        f"ASTRA cone_vec, mm, {geometry.views} views of a {geometry.width} x {geometry.height} detector: source, "
        "detector centre, u (column + 1), v (row + 1).\nProjections for ASTRA: stack.transpose(1, 0, 2) "
        "(rows, views, columns), rows in the order rendered; volume geometry in mm."))
    return buffer.getvalue()


def _leap_npz(geometry) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **leap_modular_beam(geometry))
    return buffer.getvalue()


# file name -> its contents of a geometry (SceneError where the toolkit cannot take it)
EXPORTS = {
    ASTRA_FILE: lambda geometry: astra_cone_vec_text(geometry).encode("utf-8"),
    LEAP_FILE: _leap_npz,
    RTK_FILE: lambda geometry: rtk_geometry_xml(geometry).encode("utf-8"),
}


def toolkit_files(geometry) -> tuple[dict[str, bytes], dict[str, str]]:
    """File name -> contents of every toolkit geometry that fits ``geometry``, and file name ->
    why for those left out (RTK's XML needs a circular or helical sweep, LEAP perpendicular pixel axes)."""
    files, left_out = {}, {}
    for name, export in EXPORTS.items():
        try:
            files[name] = export(geometry)
        except SceneError as exc:
            left_out[name] = str(exc)
    return files, left_out
