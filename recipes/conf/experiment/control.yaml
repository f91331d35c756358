# @package _global_
# The recurrent control's comparison (docs/encoder.md, "The recurrent control"): today's
# sac_encoder against each of pomdp-baselines' recommendations (separate actor and critic
# encoders; zero-state 64-step slices, 64 a batch) and their TD3 configuration (td3_gru), on
# Pendulum-P; the same warm-up (5,000 frames: td3_gru's first batch is 4,096 rows) and
# evaluation schedule for every method.
#
#   python recipes/sac_cadiff.py -m preset=pendulum +experiment=control hydra/launcher=joblib hydra.launcher.n_jobs=2
# and the short Hopper-P runs, at the campaign's settings (docs/encoder.md):
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier1 +method=sac_encoder_separate,sac_encoder_slices env.name=HopperBulletEnv-v0 seed=0 collector.total_frames=15000 logger.log_dir=runs/control
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier1 +method=td3_gru env.name=HopperBulletEnv-v0 seed=0 collector.total_frames=10000 logger.log_dir=runs/control
hydra:
  sweeper:
    params:
      +method: sac_encoder,sac_encoder_separate,sac_encoder_slices,td3_gru
      seed: 0,1
  sweep:
    dir: ${logger.log_dir}/.hydra/${now:%Y-%m-%d_%H-%M-%S}
collector:
  total_frames: 15_000
  init_random_frames: 5_000
  reseed_every_frames: 3_000  # its runs' segments (checkpoints fall on their boundaries)
checkpoint:
  every_frames: 3_000  # a killed run continues from here (resume=auto)
resume: auto
logger:
  log_dir: runs/control
  progress_bar: false
