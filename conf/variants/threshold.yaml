# Sparsification ablation 'threshold': Keep nodes whose score exceeds 0.5 (soft-histogram loss, no L1).
#   lightning fit -c conf/sir.yaml -c conf/variants/threshold.yaml
trainer:
  default_root_dir: runs/threshold
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: threshold
      threshold: 0.5
