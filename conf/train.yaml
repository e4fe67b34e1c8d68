# Retraining the embedded backbone: `python -m pipeline.train` (overrides: train.seed=1 ...)
defaults:
  - override hydra/help: obsguide
  - _self_
threads: 2
paths:
  outputs: ${repo_root:}/outputs   # training-set cache (train_data/) and the default MLflow store
output: ${paths.outputs}/train/tiny.safetensors   # weights written here (+ provenance .json): backbone.weights=<this>;
                      # only output=stages/backbones/tiny/weights/tiny.safetensors replaces the shipped weights
train:
  seed: 0
  n_objects: 2400
  views_per_object: 3
  mesh_resolution: 48
  workers: 2
  vae_steps: 700
  vae_batch: 32
  vae_lr: 1.0e-3
  kl_weight: 1.0e-4
  flow_steps: 3600
  flow_batch: 48
  flow_lr: 1.0e-3           # 1e-3 beat 4e-4 clearly in 500-step trials (docs/embedded_backbone.md)
  cond_dropout: 0.1
  pointmap_prob: 0.5
  ema_decay: 0.998
  vae_from: null           # path of an earlier weights file: reuse its VAE, train only the flow
  decoder_refit_from: null # path of an earlier weights file: keep its encoder, flow and latent statistics, train only a new decoder (model.decoder_*)
  decoder_steps: 2400      # steps of that decoder-only training
  vae_max_minutes: 20.0    # wall-clock caps per phase (the step counts normally end first)
  flow_max_minutes: 55.0
views:
  size: 256
  focal: 280.0
  distance: 1.6
  elevation_min: 5.0
  elevation_max: 60.0
model:
  grid: 32
  latent: 8
  channels: 8
  patch: 2
  width: 128
  depth: 6
  heads: 4
  image: 64
  feat: 48
  sub: 4
  decoder_width: 32        # 3x3x3 trunk channels at the latent resolution (guidance runs the decoder forward and backward every step)
  decoder_blocks: 2
  decoder_tail: 32         # channels after the stride-2 upsampling
  decoder_tail_layers: 0   # extra 1x1 layers there (the first shipped decoder: width 64, tail 48, 1 extra layer)
tracking:
  enabled: true
  uri: null
hydra:
  run:
    dir: ${paths.outputs}/hydra/train/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
