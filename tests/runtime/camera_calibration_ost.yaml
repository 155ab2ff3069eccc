# Monocular calibration in the layout ROS's camera_calibration writes to ost.yaml (its yaml():
# every number "%8f", matrices as rows/cols/data flow lists, no %YAML directive). The comments
# are a user's notes, as calibration files kept in a repository carry them.
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [612.345679, 0.000000, 321.500000, 0.000000, 610.250000, 238.750000, 0.000000, 0.000000, 1.000000]
distortion_model: plumb_bob  # OpenCV's k1, k2, p1, p2, k3
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.210000, 0.083000, 0.001100, -0.000700, -0.012000]
# identity for a monocular camera
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.000000, 0.000000, 0.000000, 0.000000, 1.000000, 0.000000, 0.000000, 0.000000, 1.000000]
projection_matrix:
  rows: 3
  cols: 4
  data: [589.723022, 0.000000, 320.871094, 0.000000, 0.000000, 601.352905, 238.314331, 0.000000, 0.000000, 0.000000, 1.000000, 0.000000]
