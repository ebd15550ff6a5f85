# A config file for --config: any subset of data_schema/config.schema.json; the rest
# keeps the defaults of pipeline/config.py.
so2:
  method: tree
  tree: max-weight
measurements:
  duplicate_edges: error
