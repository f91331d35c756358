# @package _global_
# The campaign's tier 2, last part (docs/campaign.md): the two methods that lead tier 1's
# Hopper-P ranking, run three times as long (150k frames) at tier 1's settings (from
# campaign_tier1), into their own log folder: a run's folder does not name its frames, and
# a 150k run must not take a finished 50k run's place. tests/test_sweep.py checks that only
# the frames and the folder differ. Nothing in a run depends on its total frames but where
# it stops (and 50k is a multiple of the evaluation period, so the 50k run's final
# evaluation is one the 150k run makes too): a 150k run's first 50k frames are those of the
# 50k run with its seed.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_150k hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python recipes/tables.py benchmarks/results/campaign_150k
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: cadiff_latent,sac_encoder
      env.name: HopperBulletEnv-v0
      seed: 0,1,2
collector:
  total_frames: 150_000
logger:
  log_dir: runs/campaign_150k
