# @package _global_
# The campaign's tier 2, first part (docs/campaign.md): tier 1's grid on the velocity-only
# tasks (-V): the same frames, warm-up, evaluations and checkpoints (from campaign_tier1), and
# its methods, tasks and seeds in the same order (the paper's method last), repeated below
# because each experiment file states its own grid (tests/test_sweep.py checks they match).
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_v hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: sac,sac_encoder,cadiff_latent,paper
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 0,1,2
env:
  pomdp: V
