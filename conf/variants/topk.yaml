# Sparsification ablation 'topk': Learned top-k with a fixed k, soft-histogram loss, no L1 guidance.
#   lightning fit -c conf/sir.yaml -c conf/variants/topk.yaml
trainer:
  default_root_dir: runs/topk
model:
  init_args:
    graph:
      variant: topk
      k: 4
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      shared: true
