"""SIR graph operators: edge-weighted GATv2, node masks, losses, pooling, the SIR encoder."""

from sir_pyg.nn.dense_gatv2_logits import dense_gatv2_logits
from sir_pyg.nn.film_decoder import FiLMDecoder
from sir_pyg.nn.fully_connected import DenseBucket, FullyConnectedLayout, fully_connected_layout
from sir_pyg.nn.instruction_grounding_loss import (
    InstructionGroundingLoss,
    instruction_grounding_bce,
    instruction_grounding_loss,
)
from sir_pyg.nn.node_mask import (
    NodeMask,
    NoNodeMask,
    RandomNodeMask,
    ThresholdNodeMask,
    TopKNodeMask,
    full_node_mask,
    random_node_mask,
    straight_through_weight,
    threshold_node_mask,
    topk_node_mask,
)
from sir_pyg.nn.scene_graph_encoder import SceneGraphEncoder, SceneGraphEncoding
from sir_pyg.nn.soft_histogram_loss import SoftHistogramLoss, soft_histogram_loss
from sir_pyg.nn.sparse_gatv2 import SparseGATv2, masked_softmax
from sir_pyg.nn.weighted_mean_pool import WeightedMeanPool, weighted_mean_pool

__all__ = [
    "DenseBucket",
    "FiLMDecoder",
    "FullyConnectedLayout",
    "InstructionGroundingLoss",
    "NoNodeMask",
    "NodeMask",
    "RandomNodeMask",
    "SceneGraphEncoder",
    "SceneGraphEncoding",
    "SoftHistogramLoss",
    "SparseGATv2",
    "ThresholdNodeMask",
    "TopKNodeMask",
    "WeightedMeanPool",
    "dense_gatv2_logits",
    "full_node_mask",
    "fully_connected_layout",
    "instruction_grounding_bce",
    "instruction_grounding_loss",
    "masked_softmax",
    "random_node_mask",
    "soft_histogram_loss",
    "straight_through_weight",
    "threshold_node_mask",
    "topk_node_mask",
    "weighted_mean_pool",
]
