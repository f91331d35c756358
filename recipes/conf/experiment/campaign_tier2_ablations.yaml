# @package _global_
# The campaign's tier 2, third part (docs/campaign.md): the paper's ablations of our CaDiff
# (no bisimulation loss, no state denoiser, no reward denoiser) on Hopper-P at tier 1's
# settings (from campaign_tier1); tests/test_sweep.py checks that nothing else differs.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_ablations hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: no_bisim,no_obs_denoise,no_reward_denoise
      env.name: HopperBulletEnv-v0
      seed: 0,1,2
