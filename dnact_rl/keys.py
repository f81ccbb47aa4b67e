"""Every TensorDict key used by dnact-rl, defined once.

Environments, the demo store, replay buffers, modules, losses and evaluation all import
their key strings from here. Shapes below are per sample; any leading batch shape may
precede them. ``C`` cameras, ``H``×``W`` images, ``N`` sampled points, ``T`` the action
sequence horizon, ``P`` the proprioception size.

Conventions
-----------
* Quaternions are **wxyz** (SAPIEN / ManiSkill order), unit norm, world frame.
* A keyframe action is ``(x, y, z, qw, qx, qy, qz, open, ignore_collisions)`` — 9 floats —
  the target gripper (TCP) pose in the world frame, the gripper open state (1 = open)
  and the collision flag (1 = contact with scene objects is allowed on the way, as
  RLBench's ``ignore_collisions``).
* Camera extrinsics are **camera-to-world** 4×4 matrices in the OpenCV convention
  (x right, y down, z forward); intrinsics are 3×3 pinhole matrices in pixels.
"""
from __future__ import annotations

# ----------------------------------------------------------------------------- observation
#: (C, H, W, 3) uint8 RGB images of every camera.
RGB = "rgb"
#: (C, H, W) float32 depth in metres along the camera z axis; 0 where invalid.
DEPTH = "depth"
#: (C, 3, 3) float32 pinhole intrinsics.
INTRINSICS = "intrinsics"
#: (C, 4, 4) float32 camera-to-world (OpenCV) extrinsics.
EXTRINSICS = "extrinsics"
#: (C, H, W, 3) float32 world-frame xyz of every pixel (the fused point cloud before masking).
POINT_MAP = "point_map"
#: (C, H, W) bool, True where a pixel has valid depth and lies inside the workspace bounds.
POINT_MASK = "point_mask"
#: (P,) float32 low-dim state: TCP position (3), TCP quaternion wxyz (4), gripper open (1),
#: joint positions (9: 7 arm + 2 fingers), normalised keyframe index (1). P = 18.
PROPRIO = "proprio"
#: (L,) float32 sentence embedding of the language instruction (computed by the language encoder).
LANG_EMB = "lang_emb"
#: () int64 index of the task in the task suite.
TASK_ID = "task_id"
#: () int64 variation index within the task.
VARIATION = "variation"
#: () int64 index of the keyframe inside its episode (0 at reset).
KEYFRAME_INDEX = "keyframe_index"

# ----------------------------------------------------------------------------- sampled points
#: (N, 3) float32 world xyz of the points sampled for the policy.
POINTS = "points"
#: (N, 3) float32 RGB in [0, 1] of the sampled points.
POINT_RGB = "point_rgb"
#: (N, D_s) float32 frozen 3D-encoder features trilinearly sampled at POINTS (paper: v_s, D_s = 64).
SEMANTIC_FEATURES = "semantic_features"
#: (V, N) int16 / int32 ``train.point_views`` fixed draws of N points from a training sample's point pool.
POINT_VIEWS = "point_views"
#: nested TensorDict of the neighbour indices PointNeXt and the fusion decoder search on POINTS
#: (:meth:`dnact_rl.modules.pointnext.PointNeXt.plan`, :meth:`dnact_rl.modules.fusion.FusionDecoder.plan`):
#: (V, ...) per training sample with ``POINT_VIEWS``, (...) per drawn view in a training batch.
POINT_PLAN = "point_plan"

# ----------------------------------------------------------------------------- actions / targets
#: (9,) float32 keyframe action (see module docstring).
ACTION = "action"
#: (3,) float32 target translation (next keyframe TCP position).
TARGET_TRANS = "target_trans"
#: (3,) int64 target rotation bins, one per Euler axis (72 bins of 5°).
TARGET_ROT = "target_rot"
#: () int64 target gripper open state (0/1).
TARGET_OPEN = "target_open"
#: () int64 target collision flag (0/1, 1 = ignore collisions).
TARGET_COLLISION = "target_collision"
#: (T, D_a) float32 normalised action sequence following the keyframe (diffusion target a^0_T).
ACTION_SEQ = "action_seq"

# ----------------------------------------------------------------------------- model outputs
#: (3,) float32 predicted translation (Q_trans).
Q_TRANS = "q_trans"
#: (3, R) float32 rotation logits per Euler axis (Q_rot, R = 72).
Q_ROT = "q_rot"
#: (2,) float32 gripper-open logits (Q_open).
Q_OPEN = "q_open"
#: (2,) float32 collision logits (Q_collision).
Q_COLLISION = "q_collision"
#: (D_f,) float32 fused feature v_f (paper: 1024).
FUSED_FEATURE = "fused_feature"
#: (N, D_p) float32 PointNeXt features v_p.
POINT_FEATURES = "point_features"
#: (N,) float32 vote logits of the point-vote translation head (softmax over the N points = each point's weight).
VOTE_LOGITS = "vote_logits"
#: (L,) float32 instruction code: ``LANG_EMB`` whitened over the training instructions
#: (``policy.instruction_whitening``; :class:`dnact_rl.modules.q_heads.InstructionWhitening`).
INSTRUCTION_CODE = "instruction_code"

# ----------------------------------------------------------------------------- env bookkeeping
SUCCESS = "success"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
REWARD = "reward"
#: () bool, True when the motion planner failed to reach the commanded keyframe.
PLANNER_FAILED = "planner_failed"
#: () int64 index of the episode being played in an evaluation's schedule (stamped on every observation).
EVAL_EPISODE = "eval_episode"

#: Keys of one stored keyframe observation (demo store and replay buffer).
OBSERVATION_KEYS = (RGB, DEPTH, INTRINSICS, EXTRINSICS, POINT_MAP, POINT_MASK, PROPRIO, TASK_ID, VARIATION, KEYFRAME_INDEX)
#: Keys of the per-keyframe training targets.
TARGET_KEYS = (TARGET_TRANS, TARGET_ROT, TARGET_OPEN, TARGET_COLLISION, ACTION_SEQ)
