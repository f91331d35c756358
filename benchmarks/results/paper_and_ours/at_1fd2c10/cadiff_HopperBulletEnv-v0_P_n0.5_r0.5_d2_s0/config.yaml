variant: cadiff
seed: 0
device: cpu
compile: false
threads: 1
resume: null
stop_after_frames: null
env:
  name: HopperBulletEnv-v0
  pomdp: P
  obs_noise: 0.5
  reward_noise: 0.5
  norm_frames: 1000
collector:
  total_frames: 30000
  init_random_frames: 5000
  frames_per_batch: 250
  num_workers: 1
  distributed: false
  distributed_launcher: mp
buffer:
  size: 1000000
  batch_size: 64
  memmap: false
  scratch_dir: null
network:
  hidden: 256
  encoder_hidden: 64
  latent_dim: 16
  history: 16
adm:
  num_steps: 500
  delta: 2
  sampling_steps: 2
  network: mlp
  hidden: 64
bisim:
  c_r: 0.5
  c_s: 0.495
  num_samples: 1
  weight: 1.0
optim:
  lr: 0.0003
  gamma: 0.99
  tau: 0.005
  target_entropy: auto
  utd_ratio: 1.0
  max_grad_norm: 10.0
eval:
  every_frames: 5000
  episodes: 5
  max_steps: 1000
logger:
  backend: csv
  log_dir: /work/runs/old
  exp_name: null
  progress_bar: false
checkpoint:
  every_frames: 10000
  save_buffer: true
code_commit: 1fd2c101e5392f2386b05e8cece7d0711bbd3f41  # appended: the field did not exist at that commit
