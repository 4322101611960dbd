# Factorised-tensor CPU config: TensoRF's vector-matrix decomposition (nerf.fields.tensorf) with
# a small colour MLP, trained with empty-space skipping (an occupancy grid marched with the packed
# renderer) -- for scenes at 400x400 and 800x800: memory grows with the square of the resolution
# (a dense grid's with its cube) and a sample reads 18 rows of each tensor (a hash grid's 8 per
# level) with no density MLP.
#
# Memory of the field with its optimiser: 257 vertices a side, 16 + 24 components, ~8.0 M
# parameters, ~122 MB (16 bytes a parameter, checked before training starts).
#
#   nerf-train tensorf data.path=data/solids
seed: 0
data:
  path: data/blob
  bounds_from_dataset: true
sampling:
  # Rays are drawn only from pixels whose ray meets the carved visual hull (the rest render the
  # background exactly), so every ray of the batch carries gradient.
  rays_per_batch: 1536
field:
  kind: tensorf
  separate_fine: false
  tensorf:
    resolution: 257
    initial_resolution: 65
    # 64 -> 128 -> 256 cells: nested, so each upsampling keeps the field exactly.
    upsample_progress: [0.1, 0.3]
    # TensoRF's 16 density components; half its 48 appearance components and a 32-wide MLP
    # (TensoRF: 128): on 2 cores ~30 % faster steps, and on the 64 px blob the same PSNR after
    # 100 steps (42.8 against 42.5 dB).
    density_components: 16
    appearance_components: 24
    appearance_dim: 27
    density_activation: exp
    initial_alpha: 1.0e-2
    direction_frequencies: 2
    mlp_width: 32
    mlp_depth: 2
    # Five times TensoRF's factor rate and ten times its MLP rate: a budget of minutes, not 30k
    # steps (100 steps on the 64 px blob: 42.5 dB against 18.1 dB at TensoRF's rates).
    factor_lr: 0.1
    mlp_lr: 1.0e-2
    l1_density: 0.0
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
  lr: 0.1
  betas: [0.9, 0.99]
  eps: 1.0e-15
schedule:
  kind: exponential
  # TensoRF's decay to a tenth over the run.
  lr_final: 1.0e-2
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
