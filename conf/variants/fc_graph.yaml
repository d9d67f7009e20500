# Sparsification ablation 'fc_graph': Fully connected graph, every node kept (the paper's 'FC graph' row).
#   lightning fit -c conf/sir.yaml -c conf/variants/fc_graph.yaml
trainer:
  default_root_dir: runs/fc_graph
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: none
