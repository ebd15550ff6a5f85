# Four cameras given explicitly, one with its own image format.
name: explicit_4
seed: 0
image: {width: 640, height: 480, hfov_deg: 70.0}
cameras:
  - {id: north_west, position_m: [-2.0, 1.2, 3.0], yaw_deg: -10.0, tilt_deg: 35.0, roll_deg: 2.0}
  - {id: north_east, position_m: [2.0, 1.2, 3.2], yaw_deg: 15.0, tilt_deg: 32.0, roll_deg: -3.0}
  - {id: south_west, position_m: [-2.0, -1.2, 2.8], yaw_deg: 5.0, tilt_deg: 38.0, roll_deg: 0.0}
  - id: south_east
    position_m: [2.0, -1.2, 3.0]
    yaw_deg: 25.0
    tilt_deg: 36.0
    roll_deg: 1.5
    image: {width: 800, height: 600, fx: 600.0}
