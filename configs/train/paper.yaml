# The NeRF paper's setup for the Blender synthetic scenes (Mildenhall et al. 2020, section 5.3 and
# the reference code's config_lego.txt): two 8x256 MLPs with a skip at layer 4, positional
# encoding with L = 10 (position) and 4 (direction), 64 stratified + 128 importance samples,
# 1024 rays per step (config_lego.txt; the paper's text says 4096), Adam (eps 1e-7) with the
# learning rate decaying exponentially from 5e-4 to 5e-5, a 500-step centre-crop warm-up,
# compositing over white. Far too slow for a CPU (days); it documents the reference point.
#
#   nerf-train paper data.path=/path/to/nerf_synthetic/lego
seed: 0
data:
  path: data/nerf_synthetic/lego
  downscale: 1.0
  bounds_from_dataset: true
  max_memory_gb: 8.0
sampling:
  rays_per_batch: 1024
  precrop_steps: 500
  precrop_fraction: 0.5
field:
  kind: mlp
  separate_fine: true
  mlp:
    depth: 8
    width: 256
    skips: [4]
    position_frequencies: 10
    direction_frequencies: 4
    view_dependent: true
    head_width: 128
    use_pi: false
    density_activation: relu
    density_bias: 0.0
render:
  n_coarse: 64
  n_fine: 128
  near: 2.0
  far: 6.0
  spacing: linear
  perturb: true
  padding: 0.01
  background: white
optimiser:
  lr: 5.0e-4
  betas: [0.9, 0.999]
  eps: 1.0e-7
schedule:
  kind: exponential
  lr_final: 5.0e-5
train:
  max_steps: 250000
  max_seconds: null
  loss: mse
  coarse_loss_weight: 1.0
  bf16: false
logging:
  every_steps: 100
  val_every_steps: 5000
  val_views: 1
  checkpoint_every_steps: 10000
  checkpoint_every_seconds: 900
eval:
  background: white
  chunk: 8192
  video_frames: 40
  video_fps: 10
