"""Voxel volumes for the resolve kernel (kernels/resolve.cl, "Volumes"): per volume a row of
floats (its affine from the projector's local frame to voxel indices, marching step, path
terms) and of uints (voxel counts, data offset, materials), and every volume's voxels in one
float32 array."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SceneError
from ..shapes.volume import VolumeObject

VOLUME_BIT = 0x80000000  # in an object's material index: the rest numbers its volume
NO_MATERIAL = 0xFFFFFFFF
VOLUME_FLOATS = 16
VOLUME_UINTS = 8


@dataclass
class VolumeTables:
    params: np.ndarray  # (volumes or 1, VOLUME_FLOATS) float32
    dims: np.ndarray  # (volumes or 1, VOLUME_UINTS) uint32
    data: np.ndarray  # (voxels or 1,) float32

    @property
    def nbytes(self) -> int:
        return self.params.nbytes + self.dims.nbytes + self.data.nbytes


def volume_numbers(objects) -> dict[int, int]:
    """Object index -> its number among the scene's volumes."""
    return {k: n for n, k in enumerate(k for k, obj in enumerate(objects) if isinstance(obj, VolumeObject))}


def volume_tables(scene, origin: np.ndarray, material_index: dict[str, int]) -> VolumeTables:
    """The kernel's tables of ``scene``'s volumes (placeholders of one row when there are none:
    device buffers are never empty). ``origin``: the projector's local origin."""
    volumes = [obj for obj in scene.objects if isinstance(obj, VolumeObject)]
    params = np.zeros((max(1, len(volumes)), VOLUME_FLOATS), dtype=np.float32)
    dims = np.zeros((max(1, len(volumes)), VOLUME_UINTS), dtype=np.uint32)
    offset = 0
    for n, volume in enumerate(volumes):
        to_voxel = np.linalg.inv(volume.affine)[:3]  # world -> index, then from the local frame
        to_voxel[:, 3] += to_voxel[:, :3] @ origin
        terms = volume.path_terms(scene.materials)
        (material_a, scale_a, offset_a), *rest = terms
        params[n, :12] = to_voxel.ravel()
        params[n, 12:15] = volume.step_mm, scale_a, offset_a
        dims[n, :6] = (*volume.values.shape, offset, material_index[material_a], NO_MATERIAL)
        if rest:
            params[n, 15] = rest[0][1]
            dims[n, 5] = material_index[rest[0][0]]
        offset += volume.values.size
    if offset >= 2**32:
        raise SceneError(f"{scene.source}: the volumes' {offset} voxels exceed the kernel's 32-bit offsets")
    data = np.concatenate([v.values.ravel() for v in volumes]) if volumes else np.zeros(1, dtype=np.float32)
    return VolumeTables(params, dims, data)
