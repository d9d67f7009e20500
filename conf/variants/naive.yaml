# Sparsification ablation 'naive': Learned top-k with a fixed k and no soft-histogram loss.
#   lightning fit -c conf/sir.yaml -c conf/variants/naive.yaml
trainer:
  default_root_dir: runs/naive
model:
  init_args:
    graph:
      variant: naive
      k: 4
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      shared: true
