"""Feature specs of the real RLDS releases the synthetic twins copy (``flower_data.synth``).

Each spec follows the release's ``features.json`` / TFDS catalog entry: flattened keys, per-step
shapes, dtypes, image sizes and encodings, as the readers' ``StepSpec`` (the RLDS reader reads the
same specs back from the twin's features.json). Values come from ``flower_data.synth.values``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from flower_data.sources.checks import StepSpec


def T(*shape: int, dtype: str = "float32") -> StepSpec:
    return StepSpec(kind="tensor", shape=tuple(shape), dtype=dtype)


def IMG(h: int, w: int, encoding: str = "jpeg") -> StepSpec:
    return StepSpec(kind="image", shape=(h, w, 3), dtype="uint8", encoding=encoding)


TEXT = StepSpec(kind="text", dtype="str")
BOOL = T(dtype="bool")
F32 = T()


@dataclass(frozen=True, kw_only=True)
class RldsSpec:
    """A TFDS RLDS release: name, version and flattened feature specs."""

    name: str
    """TFDS name (folder name)."""
    version: str
    """TFDS version (sub-folder)."""
    steps: Mapping[str, StepSpec]
    """Flattened step features (``observation/state``)."""
    episode: Mapping[str, StepSpec]
    """Flattened episode-level features (``episode_metadata/file_path``)."""


_FLAGS = {"is_first": BOOL, "is_last": BOOL, "is_terminal": BOOL}
_REWARD_DISCOUNT = {"reward": F32, "discount": F32}
_FILE_PATH = {"episode_metadata/file_path": TEXT}

_LIBERO_STEPS = {
    "observation/image": IMG(256, 256),
    "observation/wrist_image": IMG(256, 256),
    "observation/state": T(8),
    "observation/joint_state": T(7),
    "action": T(7),
    "language_instruction": TEXT,
    **_FLAGS,
    **_REWARD_DISCOUNT,
}

RLDS_SPECS: dict[str, RldsSpec] = {
    "bridge_dataset": RldsSpec(
        name="bridge_dataset",
        version="1.0.0",
        steps={
            **{f"observation/image_{i}": IMG(256, 256) for i in range(4)},
            "observation/state": T(7),
            "action": T(7),
            "language_instruction": TEXT,
            "language_embedding": T(512),
            **_FLAGS,
            **_REWARD_DISCOUNT,
        },
        episode={
            **_FILE_PATH,
            "episode_metadata/episode_id": T(dtype="int32"),
            **{f"episode_metadata/has_image_{i}": BOOL for i in range(4)},
            "episode_metadata/has_language": BOOL,
        },
    ),
    "fractal20220817_data": RldsSpec(
        name="fractal20220817_data",
        version="0.1.0",
        steps={
            "action/base_displacement_vector": T(2),
            "action/base_displacement_vertical_rotation": T(1),
            "action/gripper_closedness_action": T(1),
            "action/rotation_delta": T(3),
            "action/terminate_episode": T(3, dtype="int32"),
            "action/world_vector": T(3),
            **_FLAGS,
            "observation/base_pose_tool_reached": T(7),
            "observation/gripper_closed": T(1),
            "observation/gripper_closedness_commanded": T(1),
            "observation/height_to_bottom": T(1),
            "observation/image": IMG(256, 320),
            "observation/natural_language_embedding": T(512),
            "observation/natural_language_instruction": TEXT,
            "observation/orientation_box": T(2, 3),
            "observation/orientation_start": T(4),
            "observation/robot_orientation_positions_box": T(3, 3),
            "observation/rotation_delta_to_go": T(3),
            "observation/src_rotation": T(4),
            "observation/vector_to_go": T(3),
            "observation/workspace_bounds": T(3, 3),
            "reward": F32,
        },
        episode={
            **{f"aspects/{k}": BOOL for k in ("already_success", "feasible", "has_aspects", "success", "undesirable")},
            **{
                f"attributes/{k}{suffix}": (TEXT if suffix else T(dtype="int64"))
                for k in ("collection_mode", "data_type", "env", "location", "objects_family", "task_family")
                for suffix in ("", "_name")
            },
        },
    ),
    "cmu_play_fusion": RldsSpec(
        name="cmu_play_fusion",
        version="0.1.0",
        steps={
            "observation/image": IMG(128, 128, "png"),
            "observation/state": T(8),
            "action": T(9),
            "language_instruction": TEXT,
            "language_embedding": T(512),
            **_FLAGS,
            **_REWARD_DISCOUNT,
        },
        episode=_FILE_PATH,
    ),
    "dobbe": RldsSpec(
        name="dobbe",
        version="0.1.0",
        steps={
            "observation/wrist_image": IMG(256, 256),
            "observation/state": T(7),
            "observation/xyz": T(3),
            "observation/rot": T(3),
            "observation/quat": T(4),
            "observation/gripper": T(1),
            "action": T(7),
            "language_instruction": TEXT,
            "language_embedding": T(512),
            **_FLAGS,
            **_REWARD_DISCOUNT,
        },
        episode=_FILE_PATH,
    ),
    "droid": RldsSpec(
        name="droid",
        version="1.0.1",
        steps={
            "observation/exterior_image_1_left": IMG(180, 320),
            "observation/exterior_image_2_left": IMG(180, 320),
            "observation/wrist_image_left": IMG(180, 320),
            "observation/joint_position": T(7, dtype="float64"),
            "observation/cartesian_position": T(6, dtype="float64"),
            "observation/gripper_position": T(1, dtype="float64"),
            "action": T(7, dtype="float64"),
            "action_dict/joint_position": T(7, dtype="float64"),
            "action_dict/joint_velocity": T(7, dtype="float64"),
            "action_dict/gripper_position": T(1, dtype="float64"),
            "action_dict/gripper_velocity": T(1, dtype="float64"),
            "action_dict/cartesian_position": T(6, dtype="float64"),
            "action_dict/cartesian_velocity": T(6, dtype="float64"),
            "language_instruction": TEXT,
            "language_instruction_2": TEXT,
            "language_instruction_3": TEXT,
            **_FLAGS,
            **_REWARD_DISCOUNT,
        },
        episode={**_FILE_PATH, "episode_metadata/recording_folderpath": TEXT},
    ),
    "libero_10_no_noops": RldsSpec(name="libero_10_no_noops", version="1.0.0", steps=_LIBERO_STEPS, episode=_FILE_PATH),
    "libero_goal_no_noops": RldsSpec(
        name="libero_goal_no_noops", version="1.0.0", steps=_LIBERO_STEPS, episode=_FILE_PATH
    ),
}

#: The tasks of each twin, by instruction: episode i performs task i % len (``tasks.task_of``), so
#: every task repeats and a held-out episode's task has training episodes too; the task decides
#: most of the motion (``flower_data.synth.tasks``). Bridge also leaves every fourth instruction
#: empty (a missing instruction, as releases have) while the robot still performs the task.
INSTRUCTIONS = {
    "bridge_dataset": ["put the spoon in the pot", "open the microwave"],
    "fractal20220817_data": ["pick rxbar chocolate from bottom drawer and place on counter", "open middle drawer"],
    "cmu_play_fusion": ["pick up the pan and place it on the grill", "open the toaster"],
    "dobbe": ["pick up the bag", "open the door"],
    "droid": ["put the marker in the cup", "close the laptop"],
    "libero_10_no_noops": [
        "put both the alphabet soup and the tomato sauce in the basket",
        "turn on the stove and put the moka pot on it",
    ],
    "libero_goal_no_noops": ["put the bowl on the plate", "open the middle drawer of the cabinet"],
}
