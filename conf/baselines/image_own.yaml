# "Own pre-trained image" baseline (the paper's node-feature table): the image baseline whose
# per-view encoder starts from the project's own pre-trained ResNet8 crop encoder (37-d; the
# crop autoencoder of the pretrain stage, no downloaded ImageNet weights), applied to the
# whole camera frame in [0, 1] and fine-tuned, one token per view, the same diffusion head.
#   lightning fit -c conf/sir.yaml -c conf/baselines/image_own.yaml
# A missing checkpoint is pre-trained before the model is built, with the pretrain: settings
# of conf/sir.yaml, on the crops of the demo file; alone:
#   python -m sir_pyg.pipeline pretrain -c conf/sir.yaml -c conf/baselines/image_own.yaml
# It is the file conf/sir.yaml's scene graphs use, so a run of either trains it for both.
trainer:
  default_root_dir: runs/image_own
model:
  init_args:
    observation: image
    image:
      out_channels: 128
      backbone: crop_encoder
      pretrained: data/encoders/crop_resnet8.pt
data:
  init_args:
    batch_size: 32
    scene_graph:
      representation: image
      crop_encoder: null
      crop_dim: 0
