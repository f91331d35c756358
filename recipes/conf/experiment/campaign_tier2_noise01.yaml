# @package _global_
# The campaign's tier 2, fourth part (docs/campaign.md): tier 1's methods on Hopper-P and
# Walker-P at noise 0.1 on observations and rewards (the paper's Table III's other column),
# with tier 1's schedule (from campaign_tier1); tests/test_sweep.py checks that only the
# noise differs. The paper's method keeps its delta (2), as at noise 0.5.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_noise01 hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: sac,sac_encoder,cadiff_latent,paper
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0
      seed: 0,1,2
env:
  obs_noise: 0.1
  reward_noise: 0.1
