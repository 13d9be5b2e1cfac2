"""Observation and action conventions shared by datasets, experts and the simulator.

Observation keys
- ``rgb_<camera>``      (H, W, 3) uint8, channel-last, 96x128 by default
- ``tactile_<finger>``  (12, 32) float32 pressure in [0, 1]
- ``pointcloud``        (P, 3) float32 points in the robot base frame
- ``features_<name>``   (D,) or (P, D) float32, pre-computed features a user brings (e.g. DINO)
- ``robot_state``       (D,) float32, any width D (the experts follow the data). The simulator's is 16-d:
                        ee position (3), ee 6-D rotation (6), gripper width (1), joints (6); imported data
                        has whatever low-dim keys ``consensus import --map a+b=robot_state`` joined

Action (10,) float32: absolute end-effector position (3), 6-D rotation (6), gripper command (1) in the
simulator; imported datasets keep their own action dim.
"""

from __future__ import annotations

IMAGE_SHAPE = (96, 128, 3)
TACTILE_SHAPE = (12, 32)
ROBOT_STATE_KEY = "robot_state"
ROBOT_STATE_LAYOUT = {"ee_pos": (0, 3), "ee_rot6d": (3, 9), "gripper_width": (9, 10), "joints": (10, 16)}
ROBOT_STATE_DIM = 16  # the simulator's robot state (ROBOT_STATE_LAYOUT); datasets may have any width
ACTION_LAYOUT = {"ee_pos": (0, 3), "ee_rot6d": (3, 9), "gripper": (9, 10)}
ACTION_DIM = 10

KEY_PREFIXES = {"rgb": "rgb_", "tactile": "tactile_", "features": "features_"}


def key_kind(key: str) -> str:
    """Which kind of observation a key holds: rgb, tactile, pointcloud, features or robot_state."""
    if key == ROBOT_STATE_KEY:
        return "robot_state"
    if key == "pointcloud":
        return "pointcloud"
    for kind, prefix in KEY_PREFIXES.items():
        if key.startswith(prefix):
            return kind
    return "unknown"


def is_image_key(key: str) -> bool:
    return key_kind(key) == "rgb"
