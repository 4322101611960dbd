# room — a closed room full of haze, lit by the sun through a small opening in the ceiling.
#
# Six diffuse walls (3 x 3 x 2 inside) with a 0.5 x 0.5 hole in the ceiling; a homogeneous haze
# (density 0.5 per unit, albedo 0.9, g = 0.6) fills the room. The sun's beam through the hole
# lights a shaft of haze and a patch of floor; everything else in the room is lit indirectly,
# which next-event estimation finds only from the few points inside the beam. The cameras are
# inside the room (orbit radius 1). The second scene of the guiding study
# (`python scripts/guiding_study.py`); as a NeRF dataset it is an inside-out capture.
#
#   nerf-make-scene room data/room
seed: 0
volumes:
  - type: sdf
    shapes:
      - shape: box
        size: [3.0, 3.0, 2.0]
    density: 0.5
    softness: 0.01
    albedo: [0.9, 0.9, 0.9]
    g: 0.6
    resolution: 16
surfaces:
  - shape: box      # floor
    size: [3.2, 3.2, 0.1]
    transform: {translate: [0.0, 0.0, -1.05]}
    material: {albedo: [0.7, 0.6, 0.5]}
  - shape: box      # wall -x
    size: [0.1, 3.2, 2.2]
    transform: {translate: [-1.55, 0.0, 0.0]}
    material: {albedo: [0.75, 0.25, 0.2]}
  - shape: box      # wall +x
    size: [0.1, 3.2, 2.2]
    transform: {translate: [1.55, 0.0, 0.0]}
    material: {albedo: [0.2, 0.4, 0.75]}
  - shape: box      # wall -y
    size: [3.2, 0.1, 2.2]
    transform: {translate: [0.0, -1.55, 0.0]}
    material: {albedo: [0.7, 0.7, 0.7]}
  - shape: box      # wall +y
    size: [3.2, 0.1, 2.2]
    transform: {translate: [0.0, 1.55, 0.0]}
    material: {albedo: [0.7, 0.7, 0.7]}
  # the ceiling: four slabs around a 0.5 x 0.5 opening centred at (-0.5, 0.4)
  - shape: box
    size: [0.85, 3.2, 0.1]
    transform: {translate: [-1.175, 0.0, 1.05]}
    material: {albedo: [0.7, 0.7, 0.7]}
  - shape: box
    size: [1.85, 3.2, 0.1]
    transform: {translate: [0.675, 0.0, 1.05]}
    material: {albedo: [0.7, 0.7, 0.7]}
  - shape: box
    size: [0.5, 1.75, 0.1]
    transform: {translate: [-0.5, -0.725, 1.05]}
    material: {albedo: [0.7, 0.7, 0.7]}
  - shape: box
    size: [0.5, 0.95, 0.1]
    transform: {translate: [-0.5, 1.125, 1.05]}
    material: {albedo: [0.7, 0.7, 0.7]}
lights:
  - type: directional
    direction: [0.35, -0.2, -1.0]
    irradiance: [12.0, 11.4, 10.4]
camera:
  resolution: 100
  radius: 1.0
  near: 0.05
  far: 6.0
  min_elevation_deg: -20.0
  test_elevation_deg: [-10.0, 20.0]
  views: {train: 40, val: 4, test: 6}
render:
  integrator: path
  spp: 16
  max_depth: 8
