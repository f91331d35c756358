# @package _global_
# The gated Kalman step before the recurrent zeta guided by zeta's previous latent instead of
# the 4-step window (issue "denoisers on the RL path", step 3: "measure both"), without and
# with its predictor's loss training zeta (the self-predictive option); one short run per
# task at tier 1's settings, seed 0, 15k frames, beside campaign_mechanism_theta_obs's runs.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_mechanism_theta_latent
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: theta_obs_kalman_latent_gated,theta_obs_kalman_latent_zeta_gated
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: "0"
collector:
  total_frames: 15_000
logger:
  log_dir: runs/mechanism
