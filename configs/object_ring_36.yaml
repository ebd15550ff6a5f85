# 36 cameras on a circle of radius 8 m, 10 deg apart, looking inward at one textured
# cylinder (1.0 m across, 1.0 m tall) on a plain ground, with a 12 deg horizontal field
# of view: near-affine views of a small depth range (the object's visible depth, 0.5 m,
# is 6 % of the distance), where two views hardly tell a turn around the object from a
# change of distance (the bas-relief ambiguity). Nearly level (tilt 2-4 deg, roll +-1 deg)
# like a ring of photographs of an object; the cameras look at the object's middle.
name: object_ring_36
seed: 0
image: {width: 640, height: 480, hfov_deg: 12.0}
scene:
  type: object
  shape: cylinder
  footprint_m: [1.0, 1.0]
  height_m: 1.0
generator:
  type: ring
  count: 36
  radius_m: 8.0
  facing: inward
  height_m: [0.85, 0.95]
  tilt_deg: [2.0, 4.0]
  roll_deg: [-1.0, 1.0]
  yaw_jitter_deg: 0.5
