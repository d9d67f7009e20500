# Sparsification ablation 'fc_graph': Fully connected graph, every node kept (the paper's 'FC graph' row).
#   lightning fit -c conf/sir.yaml -c conf/variants/fc_graph.yaml
trainer:
  default_root_dir: runs/fc_graph
model:
  init_args:
    graph:
      variant: none
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      shared: true
