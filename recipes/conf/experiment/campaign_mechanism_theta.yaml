# @package _global_
# theta's mechanism on one short run per task (issue "denoisers on the RL path", step 3:
# "mechanism first"): DMBP's theta on the raw observation (on the RL path) and our CaDiff's
# theta on the latent (off it), tier 1's settings (from campaign_tier1), seed 0, 15k frames.
# Each evaluation logs theta's MSE ratio, SURE (where the noise model holds) and information
# ratio against the clean copies (docs/recipe.md, "The information ratio").
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_mechanism_theta
defaults:
  - campaign_tier1
hydra:
  sweeper:
    params:
      +method: dmbp,cadiff_latent
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: "0"
collector:
  total_frames: 15_000
logger:
  log_dir: runs/mechanism
