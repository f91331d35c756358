variant: cadiff
algo: sac
zeta_grad: bisim
seed: 0
device: cpu
compile: false
threads: 1
resume: null
stop_after_frames: null
code_commit: e6cc7e3eadb17c81aefb8d907d5ab1e5f1038002
env:
  name: Pendulum-v1
  pomdp: P
  obs_noise: 0.1
  reward_noise: 0.1
  own_obs_noise: 0.0
  own_reward_noise: 0.0
  norm_frames: 1000
collector:
  total_frames: 24000
  init_random_frames: 1000
  frames_per_batch: 200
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
adm:
  num_steps: 500
  delta: 2
  reward_delta: 2
  sampler: ddpm
  sampling_steps: 2
  latent_on_path: true
  reward_on_path: true
  network: unet
  hidden: 64
  k0: 1
  low_step_fraction: 0.0
  term_a_weight: 1.0
  guidance_weight: 0.0
  noise_every: 10
  noise_momentum: 0.05
  whiten: false
  whiten_reg: 0.1
bisim:
  form: paper
  state_weight: 0.5
  reward_weight: 0.5
  c_r: 0.005
  c_s: 0.99
  num_samples: 2
  generation_steps: 2
  weight: 1.0
  target_tau: 0.005
optim:
  lr: 0.0003
  adam_beta1: auto
  gamma: 0.99
  tau: 0.005
  target_entropy: 0.2
  utd_ratio: 1.0
  max_grad_norm: null
  policy_delay: auto
eval:
  every_frames: 3000
  episodes: 5
  max_steps: 200
logger:
  backend: csv
  log_dir: /work/runs/new
  exp_name: paper_Pendulum-v1_P_n0.1_r0.1_s0
  progress_bar: false
checkpoint:
  every_frames: 6000
  save_buffer: true
