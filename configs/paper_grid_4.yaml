# The paper's square grid of N = n^2 cameras (Sec. 8, Fig. 6), n = 4: 3 m apart.
name: paper_grid_4
seed: 0
image: {width: 640, height: 480, hfov_deg: 70.0}
generator:
  type: grid
  rows: 4
  cols: 4
  spacing_m: 3.0
  height_m: [2.8, 3.2]
  tilt_deg: [30.0, 40.0]
  roll_deg: [-4.0, 4.0]
  yaw_deg: 0.0
  yaw_jitter_deg: 20.0
  position_jitter_m: 0.3
