# A posterior-anterior chest radiograph: one view, source 180 cm from the detector (radiography's
# "SID", the source-to-image distance, is the SDD here), the patient's centre about 15 cm in front of the
# detector, a 43 x 43 cm detector of 0.143 mm pixels; typical values. The source stands behind (+y) a
# patient facing -y, Blender's front. Lengths in mm.
import bpy
xray = bpy.context.scene.xray

xray.geometry = 'CIRCULAR'
xray.sid = 1650.0
xray.sdd = 1800.0
xray.detector_width = 3000
xray.detector_height = 3000
xray.pixel_size = (0.143, 0.143)
xray.principal_point = (0.0, 0.0)
xray.views = 1
xray.arc = 6.2831853
xray.start_angle = 3.1415927
