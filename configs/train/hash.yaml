# Hash-grid CPU config: instant-ngp's multiresolution hash encoding (nerf.fields.hash) with tiny
# MLPs, trained with empty-space skipping (an occupancy grid marched with the packed renderer) --
# for scenes at 400x400 and 800x800, where the dense grid of fast.yaml caps the detail (one voxel
# per ~4 pixels at 400x400) and its memory grows with the cube of its resolution.
#
# Memory of the field with its optimiser: 8 levels x 4 features, 2^19 rows a hashed level,
# ~11.2 M parameters, ~175 MB (16 bytes a parameter, checked before training starts).
#
#   nerf-train hash data.path=data/solids
seed: 0
data:
  path: data/blob
  bounds_from_dataset: true
sampling:
  # Rays are drawn only from pixels whose ray meets the carved visual hull (the rest render the
  # background exactly), so every ray of the batch carries gradient.
  rays_per_batch: 1536
field:
  kind: hash
  separate_fine: false
  hash:
    # Half instant-ngp's 16 levels of 2 features, as 8 of 4, and 32-wide MLPs: the same feature
    # width for half the corner lookups. On 2 cores it took 361 steps in 60 s (16 x 2, 64 wide:
    # 120-130) and reached 32.8 dB on solids at 100 px against 27.9-28.5.
    n_levels: 8
    n_features: 4
    log2_hashmap_size: 19
    base_resolution: 16
    finest_resolution: 1024
    geo_features: 15
    density_width: 32
    density_depth: 1
    color_width: 32
    color_depth: 2
    direction_frequencies: 4
    initial_alpha: 1.0e-2
    # Five times instant-ngp's rates: a budget of minutes, not 35k steps.
    table_lr: 5.0e-2
    mlp_lr: 5.0e-2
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
  lr: 5.0e-2
  betas: [0.9, 0.99]
  eps: 1.0e-15
schedule:
  kind: exponential
  lr_final: 1.5e-2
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
