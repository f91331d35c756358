# @package _global_
# The campaign's tier 2, second part (docs/campaign.md): the DMBP-style and DBC-style
# baselines on tier 1's tasks (-P, noise 0.5), with tier 1's frames, warm-up, evaluations and
# checkpoints (from campaign_tier1); tests/test_sweep.py checks that nothing else differs.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_baselines hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: dmbp,dbc
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 0,1,2
