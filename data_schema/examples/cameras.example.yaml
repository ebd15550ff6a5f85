# Example cameras.yaml: two cameras, one with a gravity vector, one with tilt/roll.
anchor: cam_00
cameras:
  - id: cam_00
    image: images/cam_00.png
    intrinsics: {fx: 554.26, fy: 554.26, cx: 319.5, cy: 239.5, width: 640, height: 480}
    gravity: [0.0, 0.9396926, 0.3420201]   # level roll, tilted 20 deg down
    gravity_sigma_deg: 0.5
    height_m: 3.0
  - id: cam_01
    image: images/cam_01.png
    intrinsics: {fx: 554.26, fy: 554.26, cx: 319.5, cy: 239.5, width: 640, height: 480}
    distortion: [-0.12, 0.03, 0.0, 0.0, 0.0]
    tilt_deg: 18.0
    roll_deg: -2.0
