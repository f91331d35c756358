# @package _global_
# The denoisers' tier (issue "denoisers on the RL path", step 4), first part: the
# configuration whose mechanism passed on Hopper-P (docs/recipe.md, "theta before zeta on
# the RL path"): the learned Kalman step on the observation before the recurrent zeta,
# guided by the window of the 4 noisy steps before t, gated by the evaluations' SURE
# (theta_obs_kalman_gated: the ungated step made Ant-P's observation worse at its first
# evaluation), seeds 0-4 at tier 1's settings (campaign_tier1), 50k frames, on Hopper-,
# Walker- and Ant-P; its controls' seeds 3-4 are campaign_tier2_denoiser_controls (seeds 0-2:
# tier 1). Walker- and Ant-P also at 150k frames (campaign_tier2_denoiser_150k), whose first
# 50k frames are these runs.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_denoiser
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: theta_obs_kalman_gated
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 0,1,2,3,4
