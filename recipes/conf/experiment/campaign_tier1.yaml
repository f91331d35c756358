# @package _global_
# The benchmark campaign's tier 1 (docs/benchmarks.md): the paper's three locomotion tasks,
# positions only (-P), noise 0.5 on observations and rewards; our CaDiff, the paper's
# (method=paper: its method at this budget), recurrent SAC and SAC; seeds 0-2; 50k frames.
# Every run has the same warm-up, evaluation schedule and checkpoints; resume=auto makes the
# command idempotent: launched again, it skips finished runs and continues unfinished ones.
#
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier1 hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python recipes/sac_cadiff.py -m +experiment=campaign_tier1 hydra/launcher=submitit_slurm
#
# Jobs run in the order of the grid below (method outermost): every (task, method) gets
# its three seeds, and the paper's method, the slowest, comes last.
hydra:
  sweeper:
    params:
      +method: sac,sac_encoder,cadiff_latent,paper
      env.name: HopperBulletEnv-v0,Walker2DBulletEnv-v0,AntBulletEnv-v0
      seed: 0,1,2
  sweep:
    dir: ${logger.log_dir}/.hydra/${now:%Y-%m-%d_%H-%M-%S}
env:
  pomdp: P
  obs_noise: 0.5
  reward_noise: 0.5
collector:
  total_frames: 50_000
  init_random_frames: 5_000
  frames_per_batch: 250
  reseed_every_frames: 5_000  # a fresh env every 5k frames: its runs' segments
eval:
  every_frames: 5_000
  episodes: 5
  max_steps: 1_000
checkpoint:
  every_frames: 5_000
resume: auto
logger:
  log_dir: runs/campaign
  progress_bar: false
