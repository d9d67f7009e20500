# Node-modality ablation 'label_points': one-hot label + PointNet features.
#   lightning fit -c conf/sir.yaml -c conf/modalities/label_points.yaml
trainer:
  default_root_dir: runs/label_points
data:
  init_args:
    scene_graph:
      modalities: [label, points]
      labels: [robot, gripper, table, red_cube, green_cube, blue_cylinder, yellow_cylinder, orange_ball, purple_mark, navy_mark, other]
      other_label: other  # distractors and anything unnamed
      point_encoder: data/encoders/pointnet.pt  # pre-trained by the data module when missing
      point_dim: 64
      num_points: 256
      crop_encoder: null
      crop_dim: 0
