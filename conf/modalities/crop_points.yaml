# Node-modality ablation 'crop_points': ResNet8 crop features + PointNet features.
#   lightning fit -c conf/sir.yaml -c conf/modalities/crop_points.yaml
trainer:
  default_root_dir: runs/crop_points
data:
  init_args:
    scene_graph:
      modalities: [crop, points]
      point_encoder: data/encoders/pointnet.pt  # pre-trained by the data module when missing
      point_dim: 64
      num_points: 256
