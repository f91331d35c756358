# @package _global_
# The denoisers' headroom, observations (issue "denoisers on the RL path", step 0;
# docs/campaign.md): recurrent SAC (sac_encoder) at tier 1's settings (from campaign_tier1)
# with clean observations, the rewards still at noise 0.5. Its gap to tier 1's sac_encoder
# runs (both noisy) is the most a perfect observation denoiser could win back at this budget.
# tests/test_sweep.py checks that only the observation noise differs.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_headroom_obs
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: sac_encoder
      env.name: HopperBulletEnv-v0,AntBulletEnv-v0,Walker2DBulletEnv-v0
      seed: 0,1,2
env:
  obs_noise: 0.0
