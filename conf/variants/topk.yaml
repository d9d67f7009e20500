# Sparsification ablation 'topk': Learned top-k with a fixed k, soft-histogram loss, no L1 guidance.
#   lightning fit -c conf/sir.yaml -c conf/variants/topk.yaml
trainer:
  default_root_dir: runs/topk
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: topk
      k: 4
