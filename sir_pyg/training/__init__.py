"""Training: the LightningModule around the policy, its schedule and callbacks."""

from sir_pyg.training.module import AgentFactory, PolicyModule, load_agent
from sir_pyg.training.rollout_callback import RolloutEvaluation
from sir_pyg.training.scene_graph_image_logger import SceneGraphImageLogger, draw_subgraph
from sir_pyg.training.schedule import warmup_step_decay

__all__ = [
    "AgentFactory",
    "PolicyModule",
    "RolloutEvaluation",
    "SceneGraphImageLogger",
    "draw_subgraph",
    "load_agent",
    "warmup_step_decay",
]
