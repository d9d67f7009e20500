# Image baseline with FiLM: the ResNet18's stages are modulated by the instruction embedding.
#   lightning fit -c conf/sir.yaml -c conf/baselines/image_film.yaml
trainer:
  default_root_dir: runs/image_film
model:
  init_args:
    observation: image_film
    image:
      out_channels: 128
data:
  init_args:
    batch_size: 32
    scene_graph:
      representation: image
      crop_encoder: null
      crop_dim: 0
