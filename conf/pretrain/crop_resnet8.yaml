# Pre-train the ResNet8 crop encoder (37-d embedding, the size of the one-hot labels; used
# with BB-Coordinates) by reconstructing 64x64 object crops from every 10th demo step.
#
#   python -m sir_pyg fit -c conf/pretrain/crop_resnet8.yaml
#
# The demo file is overridable: --data.init_args.data_path /path/to/demos.hdf5
# The frozen encoder goes to <log_dir>/encoder.pt (runs/pretrain/crop_resnet8/lightning_logs/
# version_N/) unless --model.init_args.export_path is set. On a GPU: --trainer.accelerator gpu
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 20
  log_every_n_steps: 10
  default_root_dir: runs/pretrain/crop_resnet8
model:
  class_path: sir_pyg.pretrain.CropPretrainModule
  init_args:
    encoder: resnet8
    embedding_dim: 37
    crop_size: 64
    lr: 0.001
    weight_decay: 0.0001
    background_weight: 0.1
    export_path: null
data:
  class_path: sir_pyg.pretrain.ObjectDataModule
  init_args:
    data_path: data/demos.hdf5
    kind: crops
    batch_size: 128
    num_workers: 0
    val_fraction: 0.1
    seed: 0
    every: 10
    crop_size: 64
