# @package _global_
# The campaign's tier 2, first part (docs/campaign.md): tier 1's grid on the velocity-only
# tasks (-V): the same methods, seeds, frames, warm-up, evaluations and checkpoints (taken
# from campaign_tier1), in the same order (the paper's method last).
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_v hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: sac,sac_encoder,cadiff,paper
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 0,1,2
env:
  pomdp: V
