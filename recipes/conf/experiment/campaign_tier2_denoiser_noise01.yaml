# @package _global_
# The denoisers' tier, last part (issue "denoisers on the RL path", step 4): the gated learned
# Kalman step before the recurrent zeta on Hopper-P at noise 0.1 on observations and rewards
# (the paper's Table III's other column), seeds 0-2, tier 1's schedule. Its controls are
# campaign_tier2_noise01's sac and sac_encoder runs on the same task and seeds (the same
# config but for the method; tests/test_sweep.py checks that only the noise differs from
# tier 1).
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_denoiser_noise01
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: theta_obs_kalman_gated
      env.name: HopperBulletEnv-v0
      seed: 0,1,2
env:
  obs_noise: 0.1
  reward_noise: 0.1
