"""The recipe's presets (``preset=<name>``: overrides on top of ``recipes/config.py``'s
defaults) and its ``method`` group (``+method=<name>``: a variant, the paper's method at a
sweep's budget, or one of the recurrent control's options)."""

from __future__ import annotations

from typing import Any

from recipes.variants import THETA_OPTIONS_BEFORE, VARIANTS

#: Presets: overrides on top of Config (``preset=<name>``).
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # The paper's CaDiff (Table II, Algorithm 1; docs/method.md §6 lists what it leaves open)
    "paper": {
        "zeta_grad": "bisim",  # Alg. 1: zeta trained by L_BS + L_BR only
        "adm": {
            # theta on zeta's latent, as the paper has it (the default cadiff's is on the
            # observation: recipes/variants.py::CADIFF_THETA); on the path (below)
            **THETA_OPTIONS_BEFORE,
            "network": "unet",
            "num_steps": 500,
            "delta": 2,  # "noise intensity of observation and reward: 2", no estimate
            "reward_delta": 2,
            "whiten": False,
            "sampler": "ddpm",  # the reverse process from x^delta: DDPM steps delta -> 0
            "sampling_steps": 2,
            "state_on_path": True,
            "reward_on_path": True,
            "k0": 1,
            "term_a_weight": 1.0,
            "low_step_fraction": 0.0,
            "guidance_weight": 0.0,
        },
        "bisim": {"form": "paper", "state_weight": 0.5, "reward_weight": 0.5, "weight": 1.0},
        "optim": {
            "lr": 3e-4,
            "gamma": 0.99,
            "tau": 0.005,
            "target_entropy": 0.2,  # as printed (docs/method.md §6)
            "max_grad_norm": None,
        },
        "collector": {
            "total_frames": 600_000,
            "init_random_frames": 10_000,
            "reseed_every_frames": 50_000,  # its segments before the option existed
        },
        "buffer": {"size": 1_000_000, "batch_size": 64, "memmap": True},
        "eval": {"every_frames": 20_000, "episodes": 10},
        "checkpoint": {"every_frames": 50_000},
    },
    "pendulum": {
        "env": {"name": "Pendulum-v1", "pomdp": "P", "obs_noise": 0.1, "reward_noise": 0.1},
        "collector": {
            "total_frames": 15_000,
            "init_random_frames": 1_000,
            "frames_per_batch": 200,
            "reseed_every_frames": 5_000,  # its segments before the option existed
        },
        "buffer": {"size": 100_000, "batch_size": 256},
        "network": {"history": 8},  # velocity R² 0.99 at noise 0.1 (docs/encoder.md)
        "eval": {"every_frames": 3_000, "episodes": 5, "max_steps": 200},
        "checkpoint": {"every_frames": 5_000},
    },
}


#: What makes ``preset=paper`` the paper's *method*: its fields in these groups (the rest is
#: its budget, replay capacity and evaluation schedule).
METHOD_GROUPS = ("zeta_grad", "adm", "bisim", "optim")


def paper_method() -> dict[str, Any]:
    """The paper preset's method fields (what ``method=paper`` sets, at a run's own budget)."""
    return {k: v for k, v in PRESETS["paper"].items() if k in METHOD_GROUPS}


#: pomdp-baselines' strongest recurrent baseline on the -P / -V tasks (``td3-gru-64-oa-
#: separate``; Ni et al. 2022, configs/pomdp/*_blt/*/td3_rnn.yml): TD3 with separate
#: 128-unit GRUs over (observation, previous action) for the actor and the critic, trained
#: from a zero state on 64-step slices (no burn-in), 64 slices an update, 2 x 256 MLPs. What
#: differs: our GRU feeds a layer-normalised 128-wide latent (theirs: the hidden state with
#: an embedding of the observation), TorchRL's TD3Loss (policy delay 2).
TD3_GRU: dict[str, Any] = {
    "variant": "sac_encoder",
    "algo": "td3",
    "network": {"separate_encoders": True, "encoder_hidden": 128, "latent_dim": 128},
    "buffer": {"burn_in": 0, "block_targets": 64, "batch_size": 64 * 64},
}


#: The recurrent control's options one at a time (docs/encoder.md), for the control
#: comparison (recipes/conf/experiment/control.yaml): separate actor and critic encoders;
#: zero-state 64-step slices at pomdp-baselines' batch (64 slices); both with TD3 (td3_gru).
CONTROLS: dict[str, dict[str, Any]] = {
    "sac_encoder_separate": {"variant": "sac_encoder", "network": {"separate_encoders": True}},
    "sac_encoder_slices": {"variant": "sac_encoder", "buffer": TD3_GRU["buffer"]},
    "td3_gru": TD3_GRU,
}


#: theta on the observation before the recurrent zeta (docs/method.md §6), no bisimulation
#: (the paper form samples latents), phi trained off the path: the candidates of the
#: denoisers' mechanism runs (recipes/conf/experiment/campaign_mechanism_theta_obs.yaml).
DENOISERS: dict[str, dict[str, Any]] = {
    "theta_obs_window": {
        "variant": "no_bisim",
        "adm": {"state_space": "observation", "guidance": "window"},
    },
    # the control: the learned Kalman step from the same window in theta's place
    "theta_obs_kalman": {
        "variant": "no_bisim",
        "adm": {"state_space": "observation", "guidance": "window", "state_denoiser": "kalman"},
    },
    # the same, gated by the evaluations' SURE (off until the first evaluation says it helps)
    "theta_obs_kalman_gated": {
        "variant": "no_bisim",
        "adm": {
            "state_space": "observation",
            "guidance": "window",
            "state_denoiser": "kalman",
            "state_on_path": "auto",
        },
    },
    # the gated step guided by zeta's previous latent (a filter over the whole history)...
    "theta_obs_kalman_latent_gated": {
        "variant": "no_bisim",
        "adm": {
            "state_space": "observation",
            "guidance": "latent",
            "state_denoiser": "kalman",
            "state_on_path": "auto",
        },
    },
    # ...and with its predictor's loss training zeta (self-predictive: zeta learns to filter
    # from the noisy observations alone, not only from the critic)
    "theta_obs_kalman_latent_zeta_gated": {
        "variant": "no_bisim",
        "adm": {
            "state_space": "observation",
            "guidance": "latent",
            "state_denoiser": "kalman",
            "state_on_path": "auto",
            "state_trains_zeta": True,
        },
    },
}


#: Our CaDiff before the denoisers' tier (tier 1's ``cadiff``, docs/method.md §6): theta on
#: zeta's latent, off the path, with the paper-form bisimulation.
CADIFF_LATENT: dict[str, Any] = {"variant": "cadiff", "adm": dict(THETA_OPTIONS_BEFORE)}


def methods() -> dict[str, dict[str, Any]]:
    """``method=<name>``, one axis of a sweep (recipes/conf/experiment/): every variant with
    our defaults, ``cadiff_latent`` (:data:`CADIFF_LATENT`), ``paper`` (the paper's CaDiff
    method on the run's budget) and the recurrent control's options (:data:`CONTROLS`;
    ``td3_gru``: pomdp-baselines' recurrent TD3) and the observation denoisers' candidates
    (:data:`DENOISERS`)."""
    named = {name: {"variant": name} for name in VARIANTS}  # the Variant literal's
    return {
        **named,
        "cadiff_latent": CADIFF_LATENT,
        "paper": {"variant": "cadiff", **paper_method()},
        **CONTROLS,
        **DENOISERS,
    }
