# glossy — view-dependent highlights: glossy objects under a point light and an area light.
#
# Three glossy (Lambertian + GGX) objects of decreasing roughness and a diffuse base slab,
# lit by a point light, a small emissive panel (an area light, visible in the images) and a dim
# uniform environment; path traced. The highlights move with the camera, so a NeRF must use the
# view direction to fit them.
#
#   nerf-make-scene glossy data/glossy
seed: 0
surfaces:
  - shape: box
    size: [2.4, 2.4, 0.15]
    transform: {translate: [0.0, 0.0, -0.7]}
    material: {albedo: {type: checker, color_a: [0.7, 0.7, 0.7], color_b: [0.3, 0.3, 0.3], scale: 2.5}}
  - shape: icosphere
    radius: 0.4
    subdivisions: 4
    transform: {translate: [-0.55, -0.3, -0.22]}
    material: {kind: glossy, albedo: [0.75, 0.1, 0.1], specular: 0.5, roughness: 0.2}
  - shape: torus
    major_radius: 0.35
    minor_radius: 0.12
    transform: {translate: [0.55, -0.25, -0.5]}
    material: {kind: glossy, albedo: [0.1, 0.3, 0.75], specular: 0.6, roughness: 0.35}
  - shape: cylinder
    radius: 0.25
    height: 0.8
    transform: {translate: [0.05, 0.55, -0.22]}
    material: {kind: glossy, albedo: [0.8, 0.7, 0.2], specular: 0.4, roughness: 0.5}
  - shape: box
    size: [0.6, 0.6, 0.04]
    transform: {translate: [0.0, 0.0, 1.2]}
    material: {albedo: [0.0, 0.0, 0.0], emission: [6.0, 5.6, 5.0]}
lights:
  - type: point
    position: [1.2, -1.2, 1.0]
    intensity: [4.0, 4.0, 4.0]
environment:
  type: uniform
  color: [0.08, 0.08, 0.1]
camera:
  resolution: 100
  views: {train: 100, val: 5, test: 20}
render:
  integrator: path
  spp: 32
  # Val and test views get 4x spp (128), every path through its own point of the pixel: their
  # own Monte Carlo error (*_stderr.exr) caps a perfect model near 34 dB PSNR. Five val views
  # keep the render time down (val only monitors training).
  max_depth: 4
