# A specimen or small-animal micro-CT: typical values (source to rotation axis 150 mm, source to detector
# 300 mm, so a magnification of 2; a 1024 x 1024 flat panel of 50 um pixels: 25 um at the axis; 720 views
# over a full turn). Lengths in mm.
import bpy
xray = bpy.context.scene.xray

xray.geometry = 'CIRCULAR'
xray.sid = 150.0
xray.sdd = 300.0
xray.detector_width = 1024
xray.detector_height = 1024
xray.pixel_size = (0.05, 0.05)
xray.principal_point = (0.0, 0.0)
xray.views = 720
xray.arc = 6.2831853
xray.start_angle = 0.0
