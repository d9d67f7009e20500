# Predicted scene graphs: nodes from the learned RGB-D instance segmenter instead of the
# simulator's segmentation (sir_pyg/encoders/instance_segmenter.py), so the policy needs
# no segmentation at run time. The segmenter is trained on the demo file's renders by the
# pretrain stage when the checkpoint is missing (sir_pyg/pretrain/segmenter.py).
#   lightning fit -c conf/sir.yaml -c conf/graphs/predicted.yaml
trainer:
  default_root_dir: runs/sir_predicted
data:
  init_args:
    scene_graph:
      segmenter: data/encoders/segmenter.pt
      min_confidence: 0.5  # predicted instances below this mean probability are dropped
segmenter:
  # every 8th step, at most 1,200 steps (2,400 views of two cameras): the ~2,000 views that
  # 15 epochs fit into the 20-minute budget on 2 cores (docs/benchmarks.md, "Segmenter");
  # a larger demo file is read at a wider stride (16 on the suite's 240 demos) instead
  every: 8
  max_frames: 1200
  epochs: 15
