# Sparsification ablation 'sir_l1': SIR with the paper's instruction L1 loss on the node
# weights instead of conf/sir.yaml's cross-entropy on the node scores (see
# sir_pyg/nn/instruction_grounding_loss.py for why the main job does not use it).
#   lightning fit -c conf/sir.yaml -c conf/variants/sir_l1.yaml
trainer:
  default_root_dir: runs/sir_l1
model:
  init_args:
    graph:  # the keys not set here are conf/sir.yaml's
      variant: sir
      grounding_loss: l1
