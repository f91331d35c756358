# @package _global_
# The denoisers' headroom, rewards (issue "denoisers on the RL path", step 0; docs/campaign.md):
# recurrent SAC (sac_encoder) at tier 1's settings (from campaign_tier1) with clean rewards,
# the observations still at noise 0.5. Its gap to tier 1's sac_encoder runs (both noisy) is
# the most a perfect reward denoiser could win back at this budget. tests/test_sweep.py checks
# that only the reward noise differs. Ant-P before Walker-P: Ant-P is where phi denoises most.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_headroom_reward
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: sac_encoder
      env.name: HopperBulletEnv-v0,AntBulletEnv-v0,Walker2DBulletEnv-v0
      seed: 0,1,2
env:
  reward_noise: 0.0
