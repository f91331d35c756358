"""Default tensordict keys, defined once and used everywhere (docs/method.md §1, §4)."""

from __future__ import annotations

from tensordict.utils import NestedKey, unravel_key_to_tuple

OBSERVATION = "observation"
ACTION = "action"
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
NEXT = "next"

#: Suffix of the clean (masked, not noised) copies kept for evaluation only.
CLEAN_SUFFIX = "_clean"
OBSERVATION_CLEAN = OBSERVATION + CLEAN_SUFFIX
REWARD_CLEAN = REWARD + CLEAN_SUFFIX

#: Encoder output (noised causal state ``s_tilde``) and ADM outputs.
STATE_NOISY = "state_noisy"
STATE = "state_denoised"
REWARD_DENOISED = "reward_denoised"

#: Guidance of the ADM at step t: the previous denoised causal state and action.
PREV_STATE = "prev_state_denoised"
PREV_ACTION = "prev_action"

#: Window of the last H (observation, previous action) rows read by the encoder zeta.
HISTORY = "observation_history"


def is_clean_key(key: NestedKey) -> bool:
    """Whether ``key`` (a str or any nested tuple key) names a clean copy.

    No policy, encoder, denoiser or loss may read a clean key (docs/method.md §1).
    """
    leaf = unravel_key_to_tuple(key)[-1]
    return leaf.endswith(CLEAN_SUFFIX)
