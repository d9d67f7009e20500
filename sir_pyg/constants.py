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
ACTION_MASK = "action_mask"  # [1, T] bool, False on steps padded past the episode's end
PROPRIO = "proprio"  # [1, P] float32 proprioception (eef position, quaternion, fingers)
STEP = "step"  # [1] long, the control step of the sample
IMAGE = "image"  # [1, V, 3, H, W] uint8 camera images (image baselines)
POINTS = "points"  # [1, P, 6] float32 world xyz + rgb (point-cloud baselines)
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

# --- defaults of the authors' public code (intuitive-robots/SIR_Model) ------------------
HISTOGRAM_BINS = 10
HISTOGRAM_SIGMA = 0.05
HISTOGRAM_WEIGHT = 0.1
ACTION_CHUNK = 10

# --- observation contract and demo HDF5 layout (sir_pyg/data/observation.py) ------------
# robomimic / RoboCasa v0.2 layout: data/demo_N/{actions, states, obs/<camera>_<suffix>},
# attribute `ep_meta` (JSON) per demo with at least `lang`.
HDF5_DATA = "data"
HDF5_DEMO_PREFIX = "demo_"
HDF5_ACTIONS = "actions"
HDF5_STATES = "states"
HDF5_OBS = "obs"
HDF5_EP_META = "ep_meta"
EP_META_LANG = "lang"  # instruction string (RoboCasa's key)
EP_META_TASK = "task"
EP_META_RELEVANT = "relevant"  # list of instruction-relevant instance names
EP_META_ID_TO_NAME = "id_to_name"  # {"<id>": "<instance name>"} for segmentation ids
OBS_RGB_SUFFIX = "_image"  # RoboCasa's RGB key suffix
OBS_DEPTH_SUFFIX = "_depth"
OBS_SEGMENTATION_SUFFIX = "_segmentation_instance"
OBS_INTRINSICS_SUFFIX = "_intrinsics"
OBS_EXTRINSICS_SUFFIX = "_extrinsics"
OBS_PROPRIO = "robot0_proprio"
#: Largest plausible depth in metres: MuJoCo's far plane for the embedded suite is a few
#: metres, a real RGB-D camera's range tens; a larger value is a damaged file or a bug.
MAX_DEPTH_M = 1000.0

# --- rollout episode records (JSONL, one episode a line; read by sir_pyg/explain) -------
REC_EPISODE_ID = "episode_id"
REC_MODEL = "model"
REC_TRAIN_SEED = "train_seed"  # int or null
REC_TASK = "task"
REC_FAMILY = "family"
REC_INSTRUCTION = "instruction"
REC_SEED = "seed"  # evaluation seed
REC_DISTRACTORS = "distractors"  # number of distractor objects
REC_DISTRACTOR_NAMES = "distractor_names"  # instance names of the distractors
REC_RELEVANT = "relevant"  # sorted instruction-relevant instance names
REC_SUCCESS = "success"
REC_STEPS = "steps"
REC_WALL_TIME = "wall_time_s"
REC_FAILURE = "failure"  # null or reason string
REC_PLANS = "plans"  # list of replanning steps
REC_PLAN_STEP = "step"
REC_PLAN_VIEWS = "views"  # view name -> view sub-graph
REC_PLAN_FRAME = "frame"  # optional PNG path, relative to the JSONL file's directory
REC_PLAN_GRAD_CAM = "grad_cam"  # optional: camera -> Grad-CAM summary (image baselines)
REC_GRAD_CAM_SHARE = "share"  # the map's mass share on the relevant pixels, or null
REC_GRAD_CAM_RELEVANT_AREA = "relevant_area"  # the relevant pixels' area fraction (chance)
REC_VIEW_NAMES = "names"
REC_VIEW_KEPT = "kept"
REC_VIEW_SCORE = "score"
REC_VIEW_WEIGHT = "weight"
ROBOT_NODES = ("robot", "gripper")  # embodiment nodes, not instructed objects

# --- rollout runner (sir_pyg/eval/; record keys are the REC_* above) --------------------
FAILURE_NAN_ACTION = "nan_action"  # a plan's chunk held NaN/inf
FAILURE_INSTABILITY = "instability"  # an environment's instability check, by default
FAILURE_MUJOCO = "mujoco_instability"  # "mujoco_instability: <message>"
FAILURE_WORKER_CRASH = "worker_crash"  # "worker_crash: <message>"
FAILURE_EXCEPTION = "exception"  # "exception: <type>: <message>"
METRIC_ROLLOUT_SUCCESS = "rollout/success"  # + "/<task>" per task
UNTRAINED_SUFFIX = "_untrained"  # model of the untrained baseline's records: "<model>_untrained"
