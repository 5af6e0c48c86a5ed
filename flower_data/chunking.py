"""Action chunks: for each step t of an episode, the H actions ``a[t .. t+H-1]``, with a mask.

``chunk_actions(actions_TD, H, repeat_mask_D)`` gives ``chunks_THD`` (same dtype as the actions)
and ``valid_TH`` (bool). Chunks are cut in raw units, before normalisation, so padding means what
it says in the robot's units. Past the last step (``t + h >= T``):

* dims with ``repeat_mask`` False (relative / delta dims) are 0: no motion;
* dims with ``repeat_mask`` True (absolute dims and grippers) repeat the last action ``a[T-1]``:
  hold the last target;
* ``valid[t, h]`` is False, so a loss can leave the padded steps out.

``ActionSpace.pad_repeat_mask()`` gives the mask of a space. Every step of an episode gets a chunk
(no frames are dropped at the end).
"""

from __future__ import annotations

import numpy as np

#: The rule as the soup index records it (``padding_rule``).
PADDING_RULE = (
    "chunk[t, h] = a[t + h] for t + h < T, cut in raw units before normalisation; past the episode end "
    "(t + h >= T) relative dims are 0 (no motion) and absolute dims and grippers repeat a[T-1]; "
    "actions_valid[t, h] = (t + h < T); every step gets a chunk"
)


def chunk_actions(actions_TD: np.ndarray, horizon: int, repeat_mask_D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(chunks [T, H, D], valid [T, H])`` by the rule in the module docstring."""
    a = np.asarray(actions_TD)
    if a.ndim != 2 or a.shape[0] < 1:
        raise ValueError(f"chunk_actions: expected actions [T, D] with T >= 1, got shape {list(a.shape)}")
    if horizon < 1:
        raise ValueError(f"chunk_actions: horizon must be >= 1, got {horizon}")
    rep = np.asarray(repeat_mask_D)
    if rep.dtype != np.bool_ or rep.shape != (a.shape[1],):
        raise ValueError(f"chunk_actions: repeat mask must be bool [{a.shape[1]}], got {rep.dtype} {list(rep.shape)}")
    T = a.shape[0]
    idx_TH = np.arange(T)[:, None] + np.arange(horizon)[None, :]
    valid_TH = idx_TH < T
    chunks_THD = a[np.minimum(idx_TH, T - 1)]  # padded steps start as copies of a[T-1] ...
    chunks_THD[~valid_TH] = np.where(rep, chunks_THD[~valid_TH], 0)  # ... and relative dims become 0
    return chunks_THD, valid_TH
