# BC-Transformer action head instead of diffusion. Deterministic output (masked MSE): the
# embedded suite's scripted experts give one answer per state, so a mixture only slows the
# fit (measured in the head's tests); use output: gmm for multi-modal human demos (RoboCasa).
#   lightning fit -c conf/sir.yaml -c conf/heads/bc_transformer.yaml
trainer:
  default_root_dir: runs/bc_transformer
model:
  init_args:
    head: bc_transformer
    bc_transformer:  # its own key: nothing of conf/sir.yaml's diffusion settings carries over
      width: 128
      encoder_layers: 2
      decoder_layers: 2
      heads: 4
      output: deterministic
