# Sparsification ablation 'sir': per-task k, soft-histogram loss and instruction grounding as
# cross-entropy on the node scores (= conf/sir.yaml; the paper's L1: conf/variants/sir_l1.yaml).
#   lightning fit -c conf/sir.yaml -c conf/variants/sir.yaml
trainer:
  default_root_dir: runs/sir
model:
  init_args:
    graph:
      variant: sir
      hidden_channels: 128
      out_channels: 128
      heads: 4
      scorer_hidden_channels: 64
      scorer_layers: 2
      histogram_weight: 0.1
      grounding_weight: 1.0
      grounding_loss: bce
      shared: true
