# X-ray materials for the file's Blender materials by their names (case does not matter): a name holding
# "bone" -> cortical bone, "blood" -> blood, "fat" or "adipose" -> adipose tissue, "heart" or "myocard" ->
# heart tissue, "contrast" or "iodine" -> contrast, "water" -> water, "soft", "tissue", "muscle" or
# "skin" -> soft tissue; other materials are left as they are.
import bpy

rules = (
    (("bone",), 'BONE'),
    (("blood",), 'BLOOD'),
    (("fat", "adipose"), 'ADIPOSE'),
    (("heart", "myocard"), 'HEART'),
    (("contrast", "iodine"), 'CONTRAST'),
    (("water",), 'WATER'),
    (("soft", "tissue", "muscle", "skin"), 'SOFT_TISSUE'),
)
for material in bpy.data.materials:
    name = material.name.lower()
    for words, preset in rules:
        if any(word in name for word in words):
            material.xray.material = preset
            material.xray.use_density_override = False
            break
