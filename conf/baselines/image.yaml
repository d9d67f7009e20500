# Image baseline: a ResNet18 (fine-tuned, random init offline) per camera image, one token per
# view, with the same diffusion head.    lightning fit -c conf/sir.yaml -c conf/baselines/image.yaml
trainer:
  default_root_dir: runs/image
model:
  init_args:
    observation: image
    image:
      out_channels: 128
data:
  init_args:
    batch_size: 32
    scene_graph:
      representation: image
      crop_encoder: null
      crop_dim: 0
