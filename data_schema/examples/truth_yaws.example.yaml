# True yaws for camnet estimate --ground-truth (data_schema/truth_yaws.schema.json).
comment: the ring of measurements.example.json
cameras:
  - {id: north, yaw_deg: 0}
  - {id: east, yaw_deg: 90}
  - {id: south, yaw_rad: 3.141592653589793}
  - {id: west, yaw_deg: -90}
