# 48 cameras on a circle of radius 10 m, 7.5 deg apart, looking inward at one textured
# cylinder (0.6 m across, 0.6 m tall) on a plain ground, with an 8 deg horizontal field
# of view: near-affine views of a small depth range (the visible depth, 0.3 m, is 3 % of
# the distance), where two views hardly tell a turn around the object from a change of
# distance (the bas-relief ambiguity). Nearly level (tilt 2.6-3.4 deg, roll +-1 deg), like a
# ring of photographs of an object. What the cameras "know" is as good as real sensors
# give it: gravity to 0.5 deg, focal length to 2 %; the images carry noise and blur.
# With these, neighbouring pairs come out confidently wrong (configs/README.md).
name: object_ring_48
seed: 0
image: {width: 640, height: 480, hfov_deg: 8.0}
scene:
  type: object
  shape: cylinder
  footprint_m: [0.6, 0.6]
  height_m: 0.6
render:
  noise_sigma_grey: 4.0
  blur_sigma_px: 1.0
  gravity_noise_deg: 0.5
  intrinsics_error_pct: 2.0
generator:
  type: ring
  count: 48
  radius_m: 10.0
  facing: inward
  height_m: [0.85, 0.9]
  tilt_deg: [2.6, 3.4]
  roll_deg: [-1.0, 1.0]
  yaw_jitter_deg: 1.5
