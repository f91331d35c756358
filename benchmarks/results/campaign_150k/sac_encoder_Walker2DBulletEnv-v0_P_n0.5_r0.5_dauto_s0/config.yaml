variant: sac_encoder
algo: sac
zeta_grad: both
seed: 0
device: cpu
compile: false
threads: 1
resume: auto
stop_after_frames: null
code_commit: 8a201a84b2089f934ff5f604c1a437cc2821e68e
env:
  name: Walker2DBulletEnv-v0
  pomdp: P
  obs_noise: 0.5
  reward_noise: 0.5
  own_obs_noise: 0.0
  own_reward_noise: 0.0
  norm_frames: 1000
collector:
  total_frames: 150000
  init_random_frames: 5000
  frames_per_batch: 250
  reseed_every_frames: 5000
  num_workers: 1
  distributed: false
  distributed_launcher: mp
buffer:
  size: 1000000
  batch_size: 64
  memmap: false
  scratch_dir: null
  burn_in: 16
  block_targets: 8
network:
  hidden: 256
  critic_hidden: auto
  encoder_hidden: 64
  latent_dim: 16
  encoder: recurrent
  history: 16
  separate_encoders: false
  actor_batch_renorm: false
adm:
  num_steps: 500
  delta: auto
  reward_delta: auto
  sampler: tweedie
  sampling_steps: 2
  state_on_path: false
  state_space: latent
  guidance: carried
  window: 4
  state_denoiser: diffusion
  reward_on_path: false
  network: mlp
  hidden: 64
  k0: 1
  low_step_fraction: 0.0
  term_a_weight: 1.0
  guidance_weight: 0.0
  noise_every: 10
  noise_momentum: 0.05
  whiten: true
  whiten_reg: 0.1
bisim:
  form: paper
  state_weight: 0.5
  reward_weight: 0.5
  c_r: 0.005
  c_s: 0.99
  num_samples: 2
  generation_steps: 2
  weight: auto
  target_tau: 0.005
optim:
  lr: auto
  adam_beta1: auto
  gamma: 0.99
  tau: 0.005
  target_entropy: auto
  utd_ratio: 1.0
  max_grad_norm: 10.0
  policy_delay: auto
eval:
  every_frames: 5000
  episodes: 5
  max_steps: 1000
logger:
  backend: csv
  log_dir: runs/campaign_150k
  exp_name: null
  progress_bar: false
checkpoint:
  every_frames: 5000
  save_buffer: true
