# Pre-train the PointNet point-cloud encoder (64-d embedding) by Chamfer reconstruction of
# centred 256-point object clouds (one per object and view) from every 10th demo step.
#
#   python -m sir_pyg fit -c conf/pretrain/pointnet.yaml
#
# The demo file is overridable: --data.init_args.data_path /path/to/demos.hdf5
# The frozen encoder goes to <log_dir>/encoder.pt (runs/pretrain/pointnet/lightning_logs/
# version_N/) unless --model.init_args.export_path is set. On a GPU: --trainer.accelerator gpu
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 20
  log_every_n_steps: 10
  default_root_dir: runs/pretrain/pointnet
model:
  class_path: sir_pyg.pretrain.PointPretrainModule
  init_args:
    embedding_dim: 64
    num_points: 256
    lr: 0.001
    weight_decay: 0.0001
    export_path: null
data:
  class_path: sir_pyg.pretrain.ObjectDataModule
  init_args:
    data_path: data/demos.hdf5
    kind: points
    batch_size: 128
    num_workers: 0
    val_fraction: 0.1
    seed: 0
    every: 10
    num_points: 256
