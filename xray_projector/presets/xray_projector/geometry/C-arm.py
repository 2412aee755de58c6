# A floor-mounted C-arm with a 30 x 40 cm flat panel, cone-beam CT over a short scan: typical values
# (source to isocentre about 78 cm, source to detector 120 cm, the panel binned 4 x 4 to 0.616 mm pixels,
# a 200 degree arc). Lengths in mm.
import bpy
xray = bpy.context.scene.xray

xray.geometry = 'CIRCULAR'
xray.sid = 785.0
xray.sdd = 1200.0
xray.detector_width = 616
xray.detector_height = 480
xray.pixel_size = (0.616, 0.616)
xray.principal_point = (0.0, 0.0)
xray.views = 248
xray.arc = 3.4906585
xray.start_angle = 0.0
