# backlit_cloud — a thick, bright, forward-scattering cloud with the sun behind it.
#
# An fBm cloud (albedo 0.995, Henyey-Greenstein g = 0.85, core density 8 per unit: tens of
# scattering events a path) lit by a sun low on the far side of the views' first quadrant and a
# dim sky. What reaches a camera facing the sun has scattered many times, mostly forwards: the
# case volume path guiding was made for (Herholz et al. 2019), and the first scene of the
# guiding study (`python scripts/guiding_study.py`). As a NeRF dataset it is a hard, noisy
# volume: 40/4/6 views at 8 spp.
#
#   nerf-make-scene backlit_cloud data/backlit_cloud
seed: 0
volumes:
  - type: fbm_cloud
    radii: [1.1, 1.1, 0.8]
    density: 8.0
    edge: 0.3
    noise_amplitude: 0.6
    frequency: 1.3
    octaves: 5
    albedo: [0.995, 0.995, 0.995]
    g: 0.85
    resolution: 64
lights:
  - type: directional
    direction: [-0.7, -0.7, -0.15]
    irradiance: [6.0, 5.7, 5.2]
environment:
  type: gradient
  top: [0.08, 0.1, 0.16]
  bottom: [0.02, 0.02, 0.02]
camera:
  resolution: 100
  views: {train: 40, val: 4, test: 6}
render:
  integrator: path
  spp: 8
  max_depth: 32
  tolerance: 0.001
