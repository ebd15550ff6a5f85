# 100 cameras on a 10 x 10 grid, 3 m apart, small 320 x 240 images (the Dask executor
# benchmark, benchmarks/dask_executor.py); otherwise as grid_5x5.yaml.
name: grid_10x10
seed: 0
image: {width: 320, height: 240, hfov_deg: 70.0}
generator:
  type: grid
  rows: 10
  cols: 10
  spacing_m: 3.0
  height_m: [2.8, 3.2]
  tilt_deg: [30.0, 40.0]
  roll_deg: [-4.0, 4.0]
  yaw_deg: 0.0
  yaw_jitter_deg: 20.0
  position_jitter_m: 0.3
