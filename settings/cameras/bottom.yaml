%YAML:1.0
---
# Bottom camera: 640x480 mono fisheye (mvBlueFOX class), 176 deg diagonal FOV, equidistant/Kannala-Brandt. Nominal values for the simulator; replace with your calibration (docs/cameras.md).
image_width: 640
image_height: 480
distortion_model: equidistant
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 255.49015823031144, 0., 319.5, 0., 255.49015823031144, 239.5,
       0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 4
   dt: d
   data: [ 0.02, -0.0050000000000000001, 0., 0. ]
