# The default network of `camnet demo` and the end-to-end test: 3 x 3 cameras, 3 m apart,
# 3 m high, looking 35 deg down, headings 0 +- 20 deg, a little roll.
name: grid_3x3
seed: 0
image: {width: 640, height: 480, hfov_deg: 70.0}
generator:
  type: grid
  rows: 3
  cols: 3
  spacing_m: 3.0
  height_m: [2.8, 3.2]
  tilt_deg: [30.0, 40.0]
  roll_deg: [-4.0, 4.0]
  yaw_deg: 0.0
  yaw_jitter_deg: 20.0
  position_jitter_m: 0.3
