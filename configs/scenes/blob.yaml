# blob — a smooth emissive Gaussian-mixture blob: the quick-start scene.
#
# Six random coloured Gaussian blobs of emissive, absorbing density (no scattering), rendered
# with the emission-absorption integrator: exactly NeRF's image model, deterministic, and with
# exact ground truth (gaussians.json: sigma(x) = sum_k a_k exp(-|x - mu_k|^2 / (2 r_k^2)), plus
# density_grid.npz). 100x100 pixels, 60/5/10 train/val/test views: the reference's exact
# quadrature costs ~1-3 s per 100x100 view on this machine, so 60 training views keep the
# dataset within a few minutes (a smooth blob needs no more). For a ~1 minute quick start:
#   nerf-make-scene blob data/blob --resolution 64 --train-views 40
#
#   nerf-make-scene blob data/blob
seed: 0
volumes:
  - type: gaussians
    count: 6
    spread: 0.7
    radius_range: [0.2, 0.4]
    peak_density_range: [10.0, 25.0]
    saturation: 0.65
camera:
  resolution: 100
  views: {train: 60, val: 5, test: 10}
render:
  integrator: emission_absorption
