# Node-modality ablation 'label_box': one-hot label + box coordinates (10 per view).
#   lightning fit -c conf/sir.yaml -c conf/modalities/label_box.yaml
trainer:
  default_root_dir: runs/label_box
data:
  init_args:
    scene_graph:
      modalities: [label, box]
      labels: [robot, gripper, table, red_cube, green_cube, blue_cylinder, yellow_cylinder, orange_ball, purple_mark, navy_mark, other]
      other_label: other  # distractors and anything unnamed
      crop_encoder: null
      crop_dim: 0
