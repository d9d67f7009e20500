# Node-modality ablation 'points': PointNet features of each object's point cloud (64-d), 3D-centroid edges.
#   lightning fit -c conf/sir.yaml -c conf/modalities/points.yaml
trainer:
  default_root_dir: runs/points
data:
  init_args:
    scene_graph:
      modalities: [points]
      point_encoder: data/encoders/pointnet.pt  # pre-trained by the data module when missing
      point_dim: 64
      num_points: 256
      crop_encoder: null
      crop_dim: 0
