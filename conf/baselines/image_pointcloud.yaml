# Image + point-cloud baseline: ResNet18 view tokens followed by point-cloud patch tokens.
#   lightning fit -c conf/sir.yaml -c conf/baselines/image_pointcloud.yaml
trainer:
  default_root_dir: runs/image_pointcloud
model:
  init_args:
    observation: image_pointcloud
    image:
      out_channels: 128
    pointcloud:
      out_channels: 128
      num_patches: 32
      patch_size: 32
data:
  init_args:
    batch_size: 32
    scene_graph:
      representation: image_pointcloud
      cloud_points: 1024
      crop_encoder: null
      crop_dim: 0
