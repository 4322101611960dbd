# solids — textured solids: opaque diffuse meshes under a sky and a sun.
#
# A checkered box, a noise-textured icosphere, a checkered torus and a noise-textured capsule
# (solid 3-D textures, so no UVs), lit by a gradient sky (never baked into the transparent PNG
# background) and a directional light; path traced with next-event estimation. Hard edges and
# high-frequency texture: harder than the blob for a NeRF. 100x100, 100/10/20 views.
#
#   nerf-make-scene solids data/solids
seed: 0
surfaces:
  - shape: box
    size: [0.8, 0.8, 0.8]
    transform: {translate: [-0.55, -0.45, -0.3], rotate: [0.0, 0.0, 25.0]}
    material:
      albedo: {type: checker, color_a: [0.85, 0.85, 0.8], color_b: [0.15, 0.2, 0.45], scale: 5.0}
  - shape: icosphere
    radius: 0.45
    transform: {translate: [0.55, -0.35, -0.25]}
    material:
      albedo: {type: noise, color_a: [0.7, 0.15, 0.05], color_b: [0.95, 0.8, 0.3], frequency: 4.0}
  - shape: torus
    major_radius: 0.45
    minor_radius: 0.14
    transform: {translate: [0.1, 0.6, 0.1], rotate: [60.0, 0.0, 10.0]}
    material:
      albedo: {type: checker, color_a: [0.1, 0.55, 0.2], color_b: [0.9, 0.9, 0.9], scale: 8.0}
  - shape: capsule
    radius: 0.18
    height: 0.7
    transform: {translate: [0.0, 0.0, 0.55], rotate: [0.0, 80.0, 0.0]}
    material:
      albedo: {type: noise, color_a: [0.2, 0.3, 0.8], color_b: [0.6, 0.85, 0.95], frequency: 6.0}
lights:
  - type: directional
    direction: [-0.4, -0.3, -1.0]
    irradiance: [2.5, 2.4, 2.2]
environment:
  type: gradient
  top: [0.45, 0.55, 0.8]
  bottom: [0.15, 0.15, 0.15]
camera:
  resolution: 100
  views: {train: 100, val: 10, test: 20}
render:
  integrator: path
  spp: 24
  max_depth: 3
