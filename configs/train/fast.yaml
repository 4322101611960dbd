# Fast CPU config: a voxel-grid radiance field (nerf.fields.grid) trained with empty-space
# skipping (an occupancy grid marched with the packed renderer, nerf.render.marching) -- the
# CPU-speed levers, for 100x100 Blender-layout scenes on two cores within a wall-clock budget.
#
#   nerf-train fast data.path=data/solids
seed: 0
data:
  path: data/blob
  bounds_from_dataset: true
sampling:
  # Rays are drawn only from pixels whose ray meets the carved visual hull (the rest render the
  # background exactly), so every ray of the batch carries gradient.
  rays_per_batch: 1536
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
    grid_lr: 0.5
    mlp_lr: 1.0e-3
    mlp_width: 32
    mlp_depth: 2
    # No total variation: carving from the alpha masks leaves no free space for floaters, and
    # TV costs as much as the samples. On datasets without alpha, try tv_density: 1.0e-5.
    tv_density: 0.0
    tv_features: 0.0
render:
  n_coarse: 64
  n_fine: 0
  background: white
occupancy:
  enabled: true
  deferred_color: true
  grid:
    resolution: 64
    n_steps: 256
    mask_carving: true
    first_update: 8
    update_every: 16
    warmup_steps: 256
    alpha_threshold: 0.01
    early_stop_eps: 1.0e-3
optimiser:
  lr: 0.5
  betas: [0.9, 0.99]
  eps: 1.0e-15
schedule:
  kind: exponential
  lr_final: 0.166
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
