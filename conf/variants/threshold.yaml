# Sparsification ablation 'threshold': Keep nodes whose score exceeds 0.5 (soft-histogram loss, no L1).
#   lightning fit -c conf/sir.yaml -c conf/variants/threshold.yaml
trainer:
  default_root_dir: runs/threshold
model:
  init_args:
    graph:
      variant: threshold
      threshold: 0.5
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      shared: true
