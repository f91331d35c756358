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

#: Encoder output ``s_tilde = zeta(window)``: the agent's latent state (the *noised* causal
#: state when the observations are perturbed; what the policy reads without theta).
LATENT = "latent"
#: theta's output ``s_hat``: the denoised latent (or observation, DMBP) the policy reads.
STATE_DENOISED = "state_denoised"
#: phi's output: the denoised reward the critic reads.
REWARD_DENOISED = "reward_denoised"
#: A slowly moving target encoder's ``zeta_bar(o_t)`` (the pairwise bisimulation's guidance).
LATENT_TARGET = "latent_target"

#: Guidance of the ADM at step t: the previous denoised state and action.
PREV_STATE_DENOISED = "prev_state_denoised"
PREV_ACTION = "prev_action"
#: Guidance of theta on the observation (``DenoiserSpec(guidance="window")``): the last k
#: rows ``[o_j, a_j, valid]`` before step t, flattened (:class:`~cadiff_torchrl.envs.
#: previous_window.PreviousWindow`); ``o_t`` itself is not in it.
PREV_WINDOW = "prev_window"
#: Guidance of theta on the observation before a recurrent zeta (``DenoiserSpec(guidance=
#: "latent")``): zeta's latent of step t - 1 as acting computed it (zeros at reset).
PREV_LATENT = "prev_latent"

#: The recurrent encoder's carried GRU state: ``h_{t-1}`` read at step t (zeros at reset) and
#: ``h_t`` written by the encoder at step t (carried into t + 1, never stored in replay).
RECURRENT_STATE = "encoder_state"
RECURRENT_STATE_OUT = "encoder_state_out"
#: The actor's own encoder (``CaDiffFrontEnd(actor_encoder=...)``, separate from the critic's):
#: its latent and its carried state.
ACTOR_LATENT = "actor_latent"
ACTOR_STATE = "actor_encoder_state"
ACTOR_STATE_OUT = "actor_encoder_state_out"
#: TorchRL's ``InitTracker`` flag: the first step of an episode.
IS_INIT = "is_init"

#: Window of the last H (observation, previous action) rows read by the encoder zeta.
HISTORY = "observation_history"


def is_clean_key(key: NestedKey) -> bool:
    """Whether ``key`` (a str or any nested tuple key) names a clean copy.

    No policy, encoder, denoiser or loss may read a clean key (docs/method.md §1).
    """
    leaf = unravel_key_to_tuple(key)[-1]
    return leaf.endswith(CLEAN_SUFFIX)
