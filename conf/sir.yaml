# The main job: SIR on the embedded robosuite tabletop suite (lift family, 5 instructions).
#
#   lightning fit -c conf/sir.yaml          (make train does this on a fresh machine)
#
# SIR = FiLMDecoder node scorer + per-task top-k (k = number of instruction-relevant nodes)
# + soft-histogram loss (0.1) + instruction grounding as cross-entropy on the node scores
# (grounding_loss: bce below; the paper's L1 on the node weights: conf/variants/sir_l1.yaml),
# two SparseGATv2 layers, crop (ResNet8, 37-d) + box node features, Split-View (one graph per
# camera), MDT-style diffusion head.
# Before fitting, the stages of sir_pyg.pipeline collect the demos with the scripted experts
# (collect: below), pre-train the crop encoder (pretrain: below) and build the scene-graph
# cache; each keeps what a killed run finished and does nothing when its output exists.
# One stage on its own: python -m sir_pyg.pipeline collect|pretrain|cache -c conf/sir.yaml
# Resume a killed run: lightning fit -c conf/sir.yaml --ckpt_path last
# Variants stack on top: lightning fit -c conf/sir.yaml -c conf/variants/topk.yaml
# EMA of the weights (Lightning's weight averaging):
#   --trainer.callbacks+=lightning.pytorch.callbacks.EMAWeightAveraging --trainer.callbacks.decay=0.999
seed_everything: 0
trainer:
  accelerator: auto
  devices: 1
  max_epochs: 30
  log_every_n_steps: 20
  gradient_clip_val: 1.0
  default_root_dir: runs/sir
  callbacks:
    # Best epoch by validation loss.
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: null  # -> <default_root_dir>/checkpoints (sir_pyg.cli)
        filename: "epoch{epoch:03d}-val{val/loss:.4f}"
        auto_insert_metric_name: false
        monitor: val/loss
        mode: min
        save_top_k: 1
        every_n_epochs: 1
    # last.ckpt after every epoch, for --ckpt_path last. Not `save_last: true` above:
    # Lightning 2.6 writes that copy only when a new best is saved, so a run whose
    # validation loss plateaus would resume from the epoch of its best, several epochs back.
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: null
        filename: last
        monitor: null
        save_top_k: 1
        every_n_epochs: 1
        enable_version_counter: false
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: sir_pyg.training.SceneGraphImageLogger
      init_args:
        every_n_epochs: 2
    - class_path: sir_pyg.training.RolloutEvaluation
      init_args:
        tasks: [lift_blue_cylinder, lift_green_cube, lift_orange_ball, lift_red_cube,
                lift_yellow_cylinder]
        episodes: 4
        every_n_epochs: 30  # = max_epochs: one final evaluation
        compare_untrained: true
        workers: 2  # both cores; the worker pool retries, then records, a hung or dead worker
        out_dir: rollouts  # -> <default_root_dir>/rollouts (sir_pyg.cli)
        model: null  # the module's model_name (sir, topk, image, ...)
        train_seed: 0
model:
  class_path: sir_pyg.training.PolicyModule
  init_args:
    observation: graph
    head: diffusion
    chunk: 10
    token_dim: 128
    # Settings of each part: sir_pyg/policies/settings.py (unknown keys are refused).
    graph:
      variant: sir
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      # BCE on the node scores, not the paper's L1 on the node weights: with five
      # candidate objects the L1 form stalls (56-59 % of graphs keep every relevant node,
      # the policy then reaches for the wrong object; sir_pyg/nn/instruction_grounding_loss.py).
      # The paper's form: -c conf/variants/sir_l1.yaml
      grounding_loss: bce
      shared: true
    diffusion:
      width: 128
      encoder_layers: 2
      decoder_layers: 3
      heads: 4
      sampling_steps: 10
    normalization: minmax
    lr: 0.001
    weight_decay: 0.001
    warmup_fraction: 0.05
    warmup_start: 0.1
    decay_every_fraction: 0.1
    decay_factor: 0.8
data:
  class_path: sir_pyg.data.datamodule.DemoDataModule
  init_args:
    data_path: data/tabletop_lift.hdf5
    text_encoder: minilm
    chunk: 10
    batch_size: 64
    val_fraction: 0.1
    num_workers: 0
    proprio: true
    scene_graph:
      modalities: [crop, box]
      views: split
      cameras: [agentview_left, agentview_right]
      crop_encoder: data/encoders/crop_resnet8.pt
      crop_dim: 37
      # bfloat16 crop encoder where the CPU has native bfloat16 units (AMX/AVX512-BF16):
      # ~3x faster crop features, embeddings within 0.3 %; float32 elsewhere
      encoder_precision: auto
      min_pixels: 10
      opening: 3
# Stages before fitting (sir_pyg.pipeline.collect, sir_pyg.pipeline.pretrain).
collect:
  tasks: [lift]
  demos_per_task: 20
  workers: 2
  noise: 0.2  # DART: executed arm actions get N(0, 0.2²), labels stay the expert's clean ones
pretrain:
  max_epochs: 2
  batch_size: 128
  every: 10
  crop_encoder: resnet8
