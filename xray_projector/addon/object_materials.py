"""Which X-ray material each part of an object has, and the scene file's material table.

The rule, one place: an object whose *Object Material* is on (``ob.xray.use_object_material``,
or a file saved before that switch set the object's material) is that material throughout;
otherwise each material slot's Blender material gives its X-ray settings (``material.xray``),
and an empty slot, or an object without slots, is the default material (soft tissue). Faces
(meshes, curves, text, metaballs: the polygons' material index) and NURBS splines (the spline's
material index) take the material of their slot; parts of one object with different X-ray
materials become separate scene objects (``addon.shape_meshes``).

No ``bpy`` import: the objects come from the caller.
"""

from __future__ import annotations

import numpy as np

from . import material_presets
from .errors import SettingsError
from .settings import MaterialSettings, material_settings, object_settings


def material_entry(settings: MaterialSettings, kind: str, owner: str) -> tuple[str, dict]:
    """(scene-file material name, spec) of one material setting, set on the ``kind`` ("object" or
    "material") named ``owner``."""
    label = f"{kind} {owner!r}"
    try:
        name, spec = material_presets.resolve(
            settings.material, settings.custom_mu, settings.use_density_override, settings.density, owner,
            settings.custom_name,
        )
    except KeyError:
        raise SettingsError(f"{label}: unknown X-ray material {settings.material!r}") from None
    if "mu" in spec and not spec["mu"] >= 0:
        raise SettingsError(f"{label}: the attenuation must not be negative, found {spec['mu']:g} /mm")
    return name, spec


def slot_materials(ob) -> list[tuple[str, dict]]:
    """Per material slot (at least one): the (name, spec) its faces or splines are made of."""
    s = object_settings(ob)
    if s.use_object_material:
        return [material_entry(s, "object", ob.name)]
    slots = list(getattr(ob, "material_slots", ()))
    if not slots:
        return [material_entry(MaterialSettings(), "object", ob.name)]
    return [
        material_entry(material_settings(slot.material), "material", slot.material.name)
        if slot.material is not None else material_entry(MaterialSettings(), "object", ob.name)
        for slot in slots
    ]


def part_materials(ob, material_indices, table: "MaterialTable") -> np.ndarray:
    """Each face's or spline's scene-file material name (an object array), from its material index;
    the materials used go into ``table``."""
    slots = slot_materials(ob)
    index = _slot_index(material_indices, len(slots))
    names = np.empty(len(slots), dtype=object)
    for k in np.unique(index):
        names[k] = table.add(*slots[k], f"object {ob.name!r}")
    return names[index]


def used_materials(ob) -> list[str]:
    """The scene-file names of the X-ray materials that ``ob``'s faces or splines use, from its data as
    stored (before modifiers; text and metaballs: every slot), to list render passes before a render."""
    slots = slot_materials(ob)
    data = ob.data
    if ob.type == "MESH":
        indices = np.empty(len(data.polygons), dtype=np.int32)
        data.polygons.foreach_get("material_index", indices)
    elif ob.type in ("SURFACE", "CURVE"):
        indices = [spline.material_index for spline in data.splines]
    else:
        indices = range(len(slots))
    return list(dict.fromkeys(slots[k][0] for k in np.unique(_slot_index(indices, len(slots)))))


def _slot_index(material_indices, slot_count: int) -> np.ndarray:
    # indices past the slots take the last slot, as Blender draws them
    return np.clip(np.asarray(material_indices, dtype=np.int64), 0, slot_count - 1)


class MaterialTable:
    """Scene-file material name -> spec, refusing one name with two different specs."""

    def __init__(self):
        self.specs: dict = {}
        self._owners: dict = {}

    def add(self, name: str, spec: dict, owner: str) -> str:
        known = self.specs.get(name)
        if known is not None and known != spec:
            raise SettingsError(
                f"{owner}: material {name!r} is {_shown(spec)} here but {_shown(known)} on {self._owners[name]}; "
                "give the custom materials different names"
            )
        self.specs[name] = spec
        self._owners.setdefault(name, owner)
        return name


def _shown(spec: dict) -> str:
    if "mu" in spec:
        return f"μ = {spec['mu']:g} /mm"
    return f"{spec['database']} at {spec['density']:g} g/cm³"
