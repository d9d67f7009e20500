# Split-View: one scene graph per camera, one embedding token per view (the main job's setting).
#   lightning fit -c conf/sir.yaml -c conf/views/split.yaml
trainer:
  default_root_dir: runs/split
data:
  init_args:
    scene_graph:
      views: split
