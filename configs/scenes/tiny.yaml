# tiny — the CI preset: renders in seconds.
#
# A dense emissive Gaussian "core" at the origin (radius 0.25, peak density 60: optical depth
# ~38 through its centre, so it looks like a soft opaque ball) above three fainter blobs,
# rendered with the deterministic emission-absorption integrator at 32x32 with 6/1/3
# train/val/test views. Cameras sit at >= 15 degrees elevation and the satellites lie around
# z = -1, so every camera sees the core's centre unoccluded and tests can check alpha and depth
# there against the analytic density written to gaussians.json.
#
#   nerf-make-scene tiny data/tiny
seed: 0
volumes:
  - type: gaussians
    blobs:
      - {center: [0.0, 0.0, 0.0], radius: 0.25, peak_density: 60.0, color: [0.9, 0.5, 0.2]}
      - {center: [0.25, -0.1, -0.95], radius: 0.14, peak_density: 8.0, color: [0.2, 0.8, 0.9]}
      - {center: [-0.2, 0.15, -1.05], radius: 0.12, peak_density: 10.0, color: [0.9, 0.9, 0.3]}
      - {center: [0.05, 0.3, -0.9], radius: 0.1, peak_density: 6.0, color: [0.6, 0.3, 0.9]}
camera:
  resolution: 32
  min_elevation_deg: 15.0
  test_elevation_deg: [20.0, 50.0]
  views: {train: 6, val: 1, test: 3}
render:
  integrator: emission_absorption
ground_truth:
  density_resolution: 32
