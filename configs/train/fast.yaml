# Fast CPU config: a voxel-grid radiance field (nerf.grid_fields) trained with empty-space
# skipping (an occupancy grid marched with the packed renderer, nerf.occupancy) -- the CPU-speed
# levers, for 100x100 Blender-layout scenes on two cores within a wall-clock budget.
#
#   nerf-train configs/train/fast.yaml data.path=data/solids
seed: 0
data:
  path: data/blob
  bounds_from_dataset: true
sampling:
  rays_per_batch: 4096
field:
  kind: grid
  separate_fine: false
  grid:
    resolution: 96
    initial_resolution: 32
    # Coarse-to-fine in fractions of the budget: a time budget has no known step count.
    upsample_progress: [0.15, 0.4]
    n_features: 12
    density_activation: exp
    initial_alpha: 1.0e-6
    grid_lr: 0.3
    mlp_lr: 1.0e-3
    mlp_width: 32
    mlp_depth: 2
    tv_density: 1.0e-5
    tv_features: 1.0e-6
render:
  n_coarse: 64
  n_fine: 0
  background: white
occupancy:
  enabled: true
  deferred_color: false
  grid:
    resolution: 64
    n_steps: 256
    first_update: 8
    update_every: 8
    warmup_steps: 256
    alpha_threshold: 0.01
    early_stop_eps: 1.0e-4
optimiser:
  lr: 0.3
  betas: [0.9, 0.99]
  eps: 1.0e-15
schedule:
  kind: exponential
  lr_final: 0.03
train:
  max_steps: null
  max_seconds: 60
  bf16: false
logging:
  every_steps: 10
  val_every_steps: 0
  checkpoint_every_steps: 1000
eval:
  background: white
  video_frames: 0
