# 10 cameras along a 22.5 m corridor, 2.5 m apart, looking along it with +-20 deg headings.
name: corridor_10
seed: 0
image: {width: 640, height: 480, hfov_deg: 70.0}
generator:
  type: line
  count: 10
  spacing_m: 2.5
  start_m: [-11.25, 0.0]
  direction_deg: 0.0
  heading_offset_deg: 0.0
  height_m: [2.8, 3.2]
  tilt_deg: [30.0, 40.0]
  roll_deg: [-4.0, 4.0]
  yaw_jitter_deg: 20.0
  position_jitter_m: 0.3
