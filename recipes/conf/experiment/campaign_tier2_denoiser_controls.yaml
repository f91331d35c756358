# @package _global_
# The denoisers' tier, its controls: recurrent SAC and SAC on Hopper-, Walker- and Ant-P,
# seeds 3-4 (seeds 0-2 are tier 1's runs), tier 1's settings, 50k frames: with
# campaign_tier2_denoiser, five seeds of each.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_denoiser_controls
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: sac_encoder,sac
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 3,4
