# Sparsification ablation 'random': k random nodes per graph (k = the task's number of relevant nodes).
#   lightning fit -c conf/sir.yaml -c conf/variants/random.yaml
trainer:
  default_root_dir: runs/random
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: random
