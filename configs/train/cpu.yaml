# CPU-sized vanilla NeRF for 100x100 images (the quick-start config): the paper's model and
# training scheme -- coarse + fine MLPs, positional encoding, stratified + hierarchical sampling,
# Adam with an exponential decay -- shrunk to fit a few minutes on two cores: 4x128 MLPs with
# L = 6 position octaves (enough for 100x100 images), 32 + 64 samples per ray, bf16 autocast, a
# higher learning rate, and a wall-clock budget that the learning-rate schedule follows.
# Speed levers, all on by default: bf16 autocast where the CPU multiplies bf16 natively
# (train.bf16: auto; elsewhere bf16 is emulated and slower than float32), the MLP's fast passes
# (field.mlp.kernel: auto = the fused pass with the native C kernels where GCC is present, and on
# CPUs with AMX the whole MLP tile by tile on the matrix units; module | torch | native | amx
# force one), fused Adam (optimiser.fused) and memory retention (train.retain_memory); README,
# Performance, gives the steps per second with and without them.
#
#   nerf-train cpu data.path=data/blob train.max_seconds=240
seed: 0
data:
  path: data/blob
  downscale: 1.0
  bounds_from_dataset: true
sampling:
  rays_per_batch: 1024
  precrop_steps: 0
  precrop_fraction: 0.5
field:
  kind: mlp
  separate_fine: true
  mlp:
    depth: 4
    width: 128
    skips: [2]
    position_frequencies: 6
    direction_frequencies: 4
    view_dependent: true
    head_width: 64
    use_pi: false
    density_activation: softplus
    density_bias: -1.0
render:
  n_coarse: 32
  n_fine: 64
  near: 2.0
  far: 6.0
  spacing: linear
  perturb: true
  background: random
optimiser:
  lr: 5.0e-3
  eps: 1.0e-7
schedule:
  kind: exponential
  lr_final: 2.5e-4
  warmup_steps: 20
train:
  max_steps: null
  max_seconds: 240
  loss: mse
  coarse_loss_weight: 1.0
  bf16: auto
logging:
  every_steps: 10
  val_every_steps: 200
  val_views: 1
  checkpoint_every_steps: 200
  checkpoint_every_seconds: 120
eval:
  background: white
  chunk: 8192
  video_frames: 24
  video_fps: 10
