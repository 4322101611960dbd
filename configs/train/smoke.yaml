# Tiny CI smoke config: a small MLP on a 24x24-ish scene, a bounded number of steps.
# tests/test_train.py trains it for real and checks that the test PSNR beats the best constant
# colour by a clear margin. Set data.path on the command line: data.path=/path/to/scene
seed: 0
data:
  path: data/tiny
  downscale: 1.0
sampling:
  rays_per_batch: 512
  precrop_steps: 0
field:
  kind: mlp
  separate_fine: true
  mlp:
    depth: 3
    width: 64
    skips: []
    position_frequencies: 6
    direction_frequencies: 2
    view_dependent: true
    head_width: 32
    density_activation: softplus
    density_bias: -1.0
render:
  n_coarse: 24
  n_fine: 24
  near: 2.0
  far: 6.0
  background: random
optimiser:
  lr: 5.0e-3
  eps: 1.0e-7
schedule:
  kind: exponential
  lr_final: 5.0e-4
train:
  max_steps: 150
  max_seconds: null
  # One thread: tiny kernels gain little from two, and lose a lot when the cores are shared.
  threads: 1
logging:
  every_steps: 25
  val_every_steps: 75
  val_views: 1
  checkpoint_every_steps: 75
  progress_bar: false
eval:
  background: white
  chunk: 8192
  video_frames: 4
  video_fps: 4
