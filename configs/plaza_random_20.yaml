# 20 cameras at random places in a 16 m x 12 m plaza, at least 2 m apart, sharing a
# heading of 90 deg (+-30 deg) so that neighbours overlap.
name: plaza_random_20
seed: 0
image: {width: 640, height: 480, hfov_deg: 70.0}
generator:
  type: random
  count: 20
  region_m: [-8.0, -6.0, 8.0, 6.0]
  min_spacing_m: 2.0
  heading: common
  yaw_deg: 90.0
  yaw_jitter_deg: 30.0
  height_m: [2.6, 3.6]
  tilt_deg: [30.0, 42.0]
  roll_deg: [-5.0, 5.0]
