# Node-modality ablation 'crop_box': ResNet8 crop features + box coordinates (the main job's setting).
#   lightning fit -c conf/sir.yaml -c conf/modalities/crop_box.yaml
trainer:
  default_root_dir: runs/crop_box
data:
  init_args:
    scene_graph:
      modalities: [crop, box]
