# Sparsification ablation 'sir': per-task k, soft-histogram loss and instruction grounding as
# cross-entropy on the node scores (= conf/sir.yaml; the paper's L1: conf/variants/sir_l1.yaml).
#   lightning fit -c conf/sir.yaml -c conf/variants/sir.yaml
trainer:
  default_root_dir: runs/sir
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: sir
      grounding_loss: bce
