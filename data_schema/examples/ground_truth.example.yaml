# ground_truth.yaml (data_schema/ground_truth.schema.json): true poses.
# R_world_from_cam = Rz(yaw) Ry(tilt) C0 Rz(roll); world z up, ground z = 0.
anchor: cam_00
cameras:
- id: cam_00
  yaw_deg: 0.0
  position_m: [0.0, 0.0, 3.0]
  R_world_from_cam:
  - [0.0, -0.3420201433256687, 0.9396926207859084]
  - [-1.0, 0.0, 0.0]
  - [0.0, -0.9396926207859084, -0.3420201433256687]
  tilt_deg: 20.0
  roll_deg: 0.0
- id: cam_01
  yaw_deg: 29.999999999999996
  position_m: [4.0, 0.0, 3.0]
  R_world_from_cam:
  - [0.5090350970186094, -0.2500037941965073, 0.823639103546332]
  - [-0.8601055757195739, -0.18463822550932402, 0.4755282581475767]
  - [0.03319139375433477, -0.9504771583621137, -0.3090169943749474]
  tilt_deg: 18.0
  roll_deg: -2.0
pairs:
- {source: cam_00, target: cam_01, overlap: 0.41}
