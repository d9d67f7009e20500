"""The benchmarks suite: the paper's experiments on the embedded tabletop suite.

    python -m benchmarks.suite run --profile quick [--only main,distractors]
    python -m benchmarks.suite status --profile quick
    python -m benchmarks.suite report --profile quick

``make bench-suite`` runs the quick profile. The pieces: :mod:`.profiles` (rows,
experiments, sizes), :mod:`.cells` (one cell's directory and state), :mod:`.runner`
(running cells here or through submitit), :mod:`.report` (tables, statistics, figures).
"""
