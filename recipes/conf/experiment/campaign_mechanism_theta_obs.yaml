# @package _global_
# theta on the observation before the recurrent zeta, one short run per task (issue
# "denoisers on the RL path", step 3, "mechanism first"): ADM on the normalised observation,
# delta from the known noise std, guided by the window of the 4 noisy steps before t and
# their actions, on the path (zeta reads its output); no bisimulation, phi off the path;
# tier 1's settings (campaign_tier1), seed 0, 15k frames; and its control, the learned
# Kalman step from the same window in theta's place (theta_obs_kalman), and the same gated
# by the evaluations' SURE (theta_obs_kalman_gated). Each evaluation logs
# theta's MSE ratio and information ratio against the clean copies and its SURE ratio.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_mechanism_theta_obs
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: theta_obs_window,theta_obs_kalman,theta_obs_kalman_gated
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: "0"
collector:
  total_frames: 15_000
logger:
  log_dir: runs/mechanism
