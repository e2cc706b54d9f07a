%YAML:1.0
---
# Gimbal camera: 640x360 mono (Zenmuse X3 720p downsampled), about 65 deg horizontal FOV. Nominal values for the simulator; replace with your calibration (docs/cameras.md).
image_width: 640
image_height: 360
distortion_model: plumb_bob
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 500., 0., 319.5, 0., 500., 179.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.080000000000000002, 0.029999999999999999, 0., 0., 0. ]
