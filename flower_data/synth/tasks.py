"""What the twins' robots do: every episode performs one of its twin's tasks, and the task, which
the instruction names and the frames show, decides most of the motion, so a policy that reads them
can predict a held-out episode's actions better than the dataset's mean action can.

    task_of(i, instructions) ──► int              episode i performs task i % len(instructions)
    pattern(task, tasks, dim) ──► [dim]           the task's motion direction, in [-1, 1] per dim
    motion(rng, direction, n) ──► [n, dim]        direction + a per-episode offset + a smooth wobble
    grasps(instruction) ──► bool                  whether the task holds an object
    task_gripper(rng, n, grasp) ──► [n]           gripper opening in [0, 1] (1 = open)

A pattern depends only on the task's index, the number of tasks and the dims: task k moves the same
way (in units of each dim's scale) in every twin and for every seed, as a skill would. Tasks differ
on every dim (two tasks: opposite signs; more: phases spread around a circle), so no dim is left to
noise alone. The twins list a grasping task (pick, put) first and an opening, closing or pushing one
second (``specs.INSTRUCTIONS``). What the episode adds (offset, wobble, when the grasp happens) is
about a quarter of the task's motion in standard deviation.
"""

from __future__ import annotations

import hashlib

import numpy as np

#: First words of the instructions whose task grasps an object (the gripper closes early and
#: stays closed until about the end); other tasks push or slide with the gripper open.
GRASP_VERBS = frozenset({"pick", "put", "move", "stack", "turn", "wipe", "place"})
#: Standard deviations, in units of the task's direction, of the per-episode offset and the wobble.
EPISODE_STD = 0.15
WOBBLE_STD = 0.2


def task_of(i: int, instructions: tuple[str, ...] | list[str]) -> int:
    """The task episode ``i`` performs: tasks take turns, so each repeats every ``len`` episodes."""
    return i % len(instructions)


def grasps(instruction: str) -> bool:
    """Whether the task named by ``instruction`` holds an object (its first word is a grasp verb)."""
    words = instruction.split()
    return bool(words) and words[0] in GRASP_VERBS


def pattern(task: int, tasks: int, dim: int) -> np.ndarray:
    """Direction ``[dim]`` of task ``task`` of ``tasks``: per dim a magnitude in [0.6, 1] times
    cos(2 pi task / tasks + phase); with two tasks the phase is 0 or pi (opposite signs)."""
    digest = hashlib.sha256(f"{dim}:{tasks}".encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "big"))
    magnitude = rng.uniform(0.6, 1.0, dim)
    if tasks == 2:
        phase = np.pi * rng.integers(0, 2, dim)
    else:
        phase = rng.uniform(0.0, 2 * np.pi, dim)
    return magnitude * np.cos(2 * np.pi * task / max(tasks, 1) + phase)


def wobble(rng: np.random.Generator, n: int, dim: int, std: float, keep: float = 0.85) -> np.ndarray:
    """Smooth zero-mean noise ``[n, dim]`` of standard deviation ``std`` (an AR(1) process)."""
    out = np.empty((n, dim))
    x = rng.normal(0.0, std, dim)
    kick = std * np.sqrt(1.0 - keep**2)
    for t in range(n):
        out[t] = x
        x = keep * x + rng.normal(0.0, kick, dim)
    return out


def motion(rng: np.random.Generator, direction: np.ndarray, n: int, *, keep: float = 0.85) -> np.ndarray:
    """``[n, dim]``: the task's ``direction`` at every step, plus an offset of this episode
    (``EPISODE_STD``) and a smooth wobble (``WOBBLE_STD``, correlation ``keep`` from step to step)."""
    dim = len(direction)
    offset = rng.normal(0.0, EPISODE_STD, dim)
    return direction + offset + wobble(rng, n, dim, WOBBLE_STD, keep)


def task_gripper(rng: np.random.Generator, length: int, grasp: bool) -> np.ndarray:
    """Gripper opening ``[T]`` in [0, 1] (1 = open), near 0 or 1 with in-between values at each
    transition. A grasp closes in the first sixth of the episode and reopens around its end
    (within the last three steps, or just after it); otherwise the gripper stays open."""
    noise = np.abs(rng.normal(0.0, 0.01, length))
    close = int(rng.integers(1, max(2, length // 6 + 1)))
    reopen = int(rng.integers(max(close + 2, length - 3), length + 3))
    if not grasp:
        return np.clip(1.0 - noise, 0.0, 1.0)
    g = np.ones(length)
    g[close:reopen] = 0.0
    g = np.where(g > 0.5, 1.0 - noise, noise)
    for i, v in ((close, 0.62), (close + 1, 0.27), (reopen, 0.45), (reopen + 1, 0.81)):
        if 0 <= i < length:
            g[i] = v
    return np.clip(g, 0.0, 1.0)
