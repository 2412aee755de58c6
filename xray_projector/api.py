"""``xray_projector.api``: the scripting API for sweeps (needs ``bpy``); see addon/api.py."""

from .addon.api import *  # noqa: F401,F403
from .addon.api import __all__  # noqa: F401
