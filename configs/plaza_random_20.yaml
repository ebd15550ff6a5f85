# 20 cameras at random places in a 12 m x 9 m plaza, at least 1.8 m apart, sharing a
# heading of 90 deg (+-15 deg) so that neighbours overlap.
name: plaza_random_20
seed: 0
image: {width: 640, height: 480, hfov_deg: 70.0}
generator:
  type: random
  count: 20
  region_m: [-6.0, -4.5, 6.0, 4.5]
  min_spacing_m: 1.8
  heading: common
  yaw_deg: 90.0
  yaw_jitter_deg: 15.0
  height_m: [2.6, 3.6]
  tilt_deg: [30.0, 42.0]
  roll_deg: [-5.0, 5.0]
