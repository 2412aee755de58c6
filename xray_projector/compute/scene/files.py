"""Writing scene files (docs/scene-format.md): for scripts that make scenes.

``write_scene_file`` writes a scene dict as JSON with its arrays as .npy
files beside it, the way ``load_scene`` reads them; ``paper_geometry`` is the
circular geometry of the paper's setup that the sample phantoms and the
benchmarks use.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def paper_geometry(views: int = 1, detector=(640, 480), **extra) -> dict:
    """The paper's circular geometry: SID 800 mm, SDD 1200 mm, pixels of 0.75 mm.

    ``extra`` adds fields after ``views`` (``start_angle``, ``arc``, ``times``...).
    """
    geometry = {"type": "circular", "sid": 800.0, "sdd": 1200.0, "detector": list(detector),
                "pixel_size": [0.75, 0.75], "views": views}
    geometry.update(extra)
    return geometry


def write_scene_file(path, scene: dict, arrays: dict | None = None) -> Path:
    """Write ``scene`` to ``path`` as JSON (indented by one, a final newline) and each of
    ``arrays`` ({path relative to the scene file's folder: array}) as a .npy file.

    The arrays come first and the JSON last, through a temporary file beside
    it, so a scene file on disk names only arrays that are there. NaN or
    infinity in ``scene`` raises ``ValueError`` (JSON has no such numbers);
    ``OSError`` is left to the caller.
    """
    path = Path(path)
    for relative, array in (arrays or {}).items():
        target = path.parent / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        np.save(target, array, allow_pickle=False)
    text = json.dumps(scene, indent=1, allow_nan=False) + "\n"
    temp = path.with_name(f".{path.name}.tmp")
    temp.write_text(text, encoding="utf-8")
    temp.replace(path)
    return path
