"""Names shared by every part of sir_pyg: scene-graph fields, variants, defaults.

Keep string constants here and import them; never retype a field name elsewhere.
"""

from __future__ import annotations

# --- scene-graph `Data` fields (schema in docs/architecture.md) ---------------------------
X = "x"  # [N, F] float32 node features
EDGE_INDEX = "edge_index"  # [2, E] long, fully connected, no self loops
EDGE_ATTR = "edge_attr"  # [E, D] float32
LABEL = "label"  # [N] long
NAMES = "names"  # list of N instance names
RELEVANT = "relevant"  # [N] bool, instruction-relevant nodes
K = "k"  # [1] long, task-specific k (number of relevant nodes)
POS = "pos"  # [N, 3] float32, 3D centroids (point-cloud modality)
ACTION = "action"  # [1, T, Da] float32 action chunk
GOAL = "goal"  # [1, G] float32 language-goal embedding
BATCH = "batch"  # [N] long, PyG batch vector

# --- sparsification variants (paper: table "sparse ablations") --------------------------
VARIANT_NONE = "none"  # fully connected graph, every node kept
VARIANT_RANDOM = "random"  # k random nodes
VARIANT_NAIVE = "naive"  # learned top-k without the soft-histogram loss
VARIANT_THRESHOLD = "threshold"  # keep nodes with score > tau
VARIANT_TOPK = "topk"  # learned top-k with a fixed k, histogram loss, no L1 guidance
VARIANT_SIR = "sir"  # per-graph (task-specific) k, histogram loss and L1 guidance
VARIANTS = (
    VARIANT_NONE,
    VARIANT_RANDOM,
    VARIANT_NAIVE,
    VARIANT_THRESHOLD,
    VARIANT_TOPK,
    VARIANT_SIR,
)

# --- authors' defaults (DESIGN.md) -------------------------------------------------------
HISTOGRAM_BINS = 10
HISTOGRAM_SIGMA = 0.05
HISTOGRAM_WEIGHT = 0.1
ACTION_CHUNK = 10
