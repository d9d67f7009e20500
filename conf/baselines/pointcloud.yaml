# Point-cloud baseline (FPV-Net style): the fused world point cloud of both cameras (objects,
# robot, table; 1024 points) as patch tokens into the action model.
#   lightning fit -c conf/sir.yaml -c conf/baselines/pointcloud.yaml
trainer:
  default_root_dir: runs/pointcloud
model:
  init_args:
    observation: pointcloud
    pointcloud:
      out_channels: 128
      num_patches: 32
      patch_size: 32
      hidden_channels: 128
data:
  init_args:
    scene_graph:
      representation: pointcloud
      cloud_points: 1024
      crop_encoder: null
      crop_dim: 0
