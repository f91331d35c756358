# @package _global_
# The denoisers' tier, second part: Walker-P and Ant-P, where the headroom runs said a
# denoiser cannot show on the final return at 50k frames (docs/results.md, "Headroom"), at
# 150k frames: the gated learned Kalman step before the recurrent zeta against its controls,
# recurrent SAC and SAC, seeds 0-4, tier 1's settings otherwise, into campaign_150k's log
# folder (a run's folder does not name its frames). A 150k run's first 50k frames are those
# of the 50k run with its seed (nothing in a run depends on its total frames but where it
# stops). Cost on this project's 2-core machines, two runs at a time (tier 1's summaries on
# these tasks: cadiff 12-21 frames/s, sac_encoder 23-42, sac 14-45): a denoiser run 2-3.5
# hours, a control 1-3.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier2_denoiser_150k hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python recipes/tables.py benchmarks/results/campaign_150k
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: theta_obs_kalman_gated,sac_encoder,sac
      env.name: Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 0,1,2,3,4
collector:
  total_frames: 150_000
logger:
  log_dir: runs/campaign_150k
