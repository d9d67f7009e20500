# The benchmarks suite's base (python -m benchmarks.suite, benchmarks/suite/profiles.py),
# stacked after conf/sir.yaml and before each row's files. The paper's setting:
# - only static-camera information reaches the policy: no proprioception token
#   (row "SIR + proprioception" adds it);
# - Split-View with one GNN per view (row "SIR shared encoder": conf/sir.yaml's one GNN);
# - the paper's L1 grounding loss (row "SIR (BCE)": conf/sir.yaml's cross-entropy).
# The suite evaluates each cell's checkpoint itself (every task, the same evaluation seeds
# for every row, with and without distractors), so no rollout callback runs during fit.
trainer:
  enable_progress_bar: false
  callbacks:
    # last.ckpt after every epoch: a killed cell resumes from it (--ckpt_path last).
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: null  # -> <default_root_dir>/checkpoints (sir_pyg.cli)
        filename: last
        monitor: null
        save_top_k: 1
        every_n_epochs: 1
        enable_version_counter: false
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  init_args:
    graph:
      shared: false
      grounding_loss: l1
data:
  init_args:
    proprio: false
