# Sparsification ablation 'naive': Learned top-k with a fixed k and no soft-histogram loss.
#   lightning fit -c conf/sir.yaml -c conf/variants/naive.yaml
trainer:
  default_root_dir: runs/naive
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: naive
      k: 4
