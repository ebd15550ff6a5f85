# A low-texture variant of object_ring_48.yaml: 48 cameras on a circle of radius 5.5 m,
# 7.5 deg apart, 14 deg horizontal field of view, looking at one cylinder (0.6 m across,
# 0.6 m tall) whose texture has few shapes and weak colour bands: 110-140 SIFT keypoints
# per image at the default contrast threshold, so pairs have 14-60 matches and few
# points are seen in three views. Gravity exact (the shared real sets' gravity comes
# from their ground truth too); focal length 2 % off, image noise and blur. Reproduces
# the coverage gap of real textureless rings (configs/README.md has the figures).
name: object_ring_lowtex_48
seed: 1
image: {width: 640, height: 480, hfov_deg: 14.0}
scene:
  type: object
  shape: cylinder
  footprint_m: [0.6, 0.6]
  height_m: 0.6
  shape_density_per_m2: 60.0
  camo_weight: 0.25
  camo_wavelength_m: 0.12
render:
  noise_sigma_grey: 4.0
  blur_sigma_px: 1.0
  gravity_noise_deg: 0.0
  intrinsics_error_pct: 2.0
generator:
  type: ring
  count: 48
  radius_m: 5.5
  facing: inward
  height_m: [0.85, 0.9]
  tilt_deg: [2.6, 3.4]
  roll_deg: [-1.0, 1.0]
  yaw_jitter_deg: 1.5
