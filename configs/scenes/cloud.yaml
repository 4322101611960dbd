# cloud — a scattering fBm cloud with a hard surface inside.
#
# An ellipsoidal cloud eroded by 5 octaves of fBm (albedo 0.9, forward scattering g = 0.4,
# baked to a 64^3 density grid that *is* the ground truth, density_grid.npz) wrapped around an
# opaque diffuse sphere, lit by a sun and a dim sky; path traced with multiple scattering. Soft,
# translucent boundaries with a surface that shows through them: the hardest geometry here.
# Path tracing a scattering volume is the expensive case on a CPU: the preset renders 40/4/6
# views at 8 spp (17-24 s on 2 cores), so its images carry Monte Carlo noise (a GT noise
# ceiling of about 32 dB on the test views); --spp 64 takes 87-122 s for about 42 dB.
#
#   nerf-make-scene cloud data/cloud
seed: 0
volumes:
  - type: fbm_cloud
    radii: [1.1, 1.1, 0.8]
    density: 6.0
    edge: 0.3
    noise_amplitude: 0.7
    frequency: 1.4
    octaves: 5
    albedo: [0.9, 0.9, 0.9]
    g: 0.4
    resolution: 64
surfaces:
  - shape: icosphere
    radius: 0.4
    material: {albedo: [0.8, 0.25, 0.1]}
lights:
  - type: directional
    direction: [-0.5, 0.2, -1.0]
    irradiance: [4.0, 3.8, 3.5]
environment:
  type: gradient
  top: [0.12, 0.15, 0.25]
  bottom: [0.03, 0.03, 0.03]
camera:
  resolution: 100
  views: {train: 40, val: 4, test: 6}
render:
  integrator: path
  spp: 8
  max_depth: 3
  tolerance: 0.001
