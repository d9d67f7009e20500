# Sparsification ablation 'random': k random nodes per graph (k = the task's number of relevant nodes).
#   lightning fit -c conf/sir.yaml -c conf/variants/random.yaml
trainer:
  default_root_dir: runs/random
model:
  init_args:
    graph:
      variant: random
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      shared: true
