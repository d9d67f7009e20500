# Fusion Graph: one node per instance over both cameras (per-view features + presence flags).
#   lightning fit -c conf/sir.yaml -c conf/views/fusion.yaml
trainer:
  default_root_dir: runs/fusion
data:
  init_args:
    scene_graph:
      views: fusion
