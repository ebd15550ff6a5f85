# 12 cameras on a circle of radius 6 m looking inward, 30 deg apart (an inward ring of 8,
# 45 deg apart, did not connect reliably): neighbours, 3.1 m apart, see the centre from
# 30 deg apart.
name: ring_12
seed: 0
image: {width: 640, height: 480, hfov_deg: 75.0}
scene: {keep_clear_m: 3.0}
generator:
  type: ring
  count: 12
  radius_m: 6.0
  facing: inward
  height_m: [2.8, 3.2]
  tilt_deg: [28.0, 34.0]
  roll_deg: [-3.0, 3.0]
  yaw_jitter_deg: 5.0
