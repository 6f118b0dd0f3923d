# The paper's ArduCam NIR pair as the simulator models it (nominal, not a calibration):
# 640x480, ~100 deg horizontal field of view, 0.10 m baseline, mild barrel distortion.
image_size: [640, 480]
left:
  K: [[268.5, 0.0, 319.5], [0.0, 268.5, 239.5], [0.0, 0.0, 1.0]]
  D: [-0.02, 0.004, 0.0, 0.0, 0.0]
right:
  K: [[268.5, 0.0, 319.5], [0.0, 268.5, 239.5], [0.0, 0.0, 1.0]]
  D: [-0.02, 0.004, 0.0, 0.0, 0.0]
R: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
T: [-0.10, 0.0, 0.0]
