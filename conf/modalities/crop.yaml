# Node-modality ablation 'crop': ResNet8 crop features (37-d) only.
#   lightning fit -c conf/sir.yaml -c conf/modalities/crop.yaml
trainer:
  default_root_dir: runs/crop
data:
  init_args:
    scene_graph:
      modalities: [crop]
