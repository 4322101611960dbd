"""The native surface kernels (``csrc/surface_kernels.c``) against the PyTorch code they
replace: from the same uniform numbers, the same light samples, MIS-weighted contributions,
shadow rays and BSDF samples to rounding, for every light kind and material, on front and back
faces; and renders by the compiled wavefront that agree with the PyTorch loop per pixel."""

import math

import pytest
import torch
import trimesh

from nerf.cameras import Rays
from nerf.reference import (
    DirectionalLight,
    EnvironmentLight,
    GridMedium,
    HomogeneousMedium,
    Material,
    MeshIntersector,
    PointLight,
    Scene,
    Surface,
    embree_available,
    native,
    native_embree,
    native_surfaces,
    path_trace,
)
from nerf.reference.vertices import light_samples, surface_vertex

needs_kernels = pytest.mark.skipif(
    not native_surfaces.available(), reason="no C compiler for the native surface kernels"
)
F64 = torch.float64
FIELDS = (
    "shadow_origin", "shadow_direction", "shadow_distance", "contribution",
    "next_origin", "next_direction", "next_weight", "next_pdf",
)  # fmt: skip


def _checker(points, normals):
    cell = torch.floor(4.0 * points).sum(-1).remainder(2.0)[:, None]
    return 0.2 + 0.6 * cell * torch.tensor([1.0, 0.6, 0.3], dtype=F64) + 0.05 * normals.abs()


def _scene(lights=True, environment=True):
    """Diffuse, glossy (two roughnesses), textured and emissive meshes under a point light, a
    sun and a gradient sky: every material and light group the kernel reads."""
    ground = trimesh.creation.box(extents=(4.0, 4.0, 0.1))
    ground.apply_translation((0.0, 0.0, -0.05))
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    ball.apply_translation((0.6, 0.0, 0.5))
    cube = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    cube.apply_translation((-0.6, 0.3, 0.3))
    cone = trimesh.creation.cone(radius=0.3, height=0.7)
    cone.apply_translation((0.0, -0.8, 0.0))
    lamp = trimesh.creation.box(extents=(0.5, 0.5, 0.05))
    lamp.apply_translation((0.0, 0.0, 2.0))
    surfaces = [
        Surface(ground, Material("diffuse", albedo=_checker)),
        Surface(ball, Material("glossy", albedo=(0.8, 0.3, 0.2), specular=0.6, roughness=0.3)),
        Surface(cube, Material("glossy", albedo=(0.2, 0.5, 0.9), specular=0.2, roughness=0.9)),
        Surface(cone, Material("diffuse", albedo=(0.7, 0.7, 0.7))),
        Surface(lamp, Material("diffuse", albedo=(0.5, 0.5, 0.5), emission=(4.0, 3.5, 3.0))),
    ]
    point = [PointLight((1.0, 1.5, 1.2), (2.0, 1.8, 1.5)), DirectionalLight((0.3, 0.2, -1.0), 2.0)]
    sky = EnvironmentLight("gradient", top=(0.6, 0.7, 0.9), bottom=(0.1, 0.1, 0.05))
    return Scene(
        surfaces=surfaces if lights else surfaces[:4],
        lights=point if lights else [],
        environment=sky if environment else None,
    )


def _hits(scene, n, seed):
    """Rays from random points around the scene towards random points of it, kept where they
    hit: front faces and, from inside the closed meshes, back faces."""
    g = torch.Generator().manual_seed(seed)
    origin = (torch.rand(n, 3, generator=g, dtype=F64) - 0.5) * torch.tensor([5.0, 5.0, 4.0])
    origin[:, 2] += 1.5
    inside = torch.rand(n, generator=g) < 0.1  # some from inside the ball: back faces
    origin[inside] = torch.tensor([0.6, 0.0, 0.5], dtype=F64)
    target = (torch.rand(n, 3, generator=g, dtype=F64) - 0.5) * 2.0
    direction = target - origin
    direction = direction / direction.norm(dim=-1, keepdim=True)
    hit = scene.intersect(origin, direction)
    keep = hit.hit
    u = torch.rand(int(keep.sum()), 7, generator=g, dtype=F64)
    return (origin[keep], direction[keep], hit.t[keep], hit.normal[keep], hit.surface[keep], u)


def _both(scene, rays):
    with native.disabled():
        reference = surface_vertex(scene, *rays, 1e-5)
    return reference, surface_vertex(scene, *rays, 1e-5)


@needs_kernels
@pytest.mark.parametrize("lights,environment", [(True, True), (True, False), (False, True)])
def test_the_kernel_computes_the_pytorch_vertex_from_the_same_uniforms(lights, environment):
    scene = _scene(lights, environment)
    rays = _hits(scene, 40000, seed=3)
    reference, vertex = _both(scene, rays)
    surface, u = rays[4], rays[5]
    assert set(surface.tolist()) == set(range(len(scene.surfaces)))  # every material
    n_groups = len(scene.light_groups())
    group = (u[:, 0] * n_groups).long()
    assert set(group.tolist()) == set(range(n_groups))  # every light group
    back = (rays[3] * rays[1]).sum(-1) > 0
    assert 0 < int(back.sum()) < back.numel()  # both sides of faces
    for name in FIELDS:
        a, b = getattr(reference, name), getattr(vertex, name)
        assert a.shape == b.shape, name
        finite = torch.isfinite(a)
        assert torch.equal(finite, torch.isfinite(b)), name
        assert torch.equal(a[~finite], b[~finite]), name
        scale = a[finite].abs().clamp_min(1.0)
        relative = (a[finite] - b[finite]).abs() / scale
        err = float(relative.max()) if relative.numel() else 0.0
        assert err < 1e-10, (name, err)
    # The samples are not degenerate: light reaches most vertices, the BSDF weights are
    # finite and the glossy lobe was taken on some rows.
    assert float((reference.contribution > 0).any(-1).double().mean()) > 0.3
    assert bool(torch.isfinite(vertex.next_weight).all())
    assert float((vertex.next_pdf > 1.0).double().mean()) > 0.01


@needs_kernels
def test_without_lights_the_kernel_samples_only_the_bsdf():
    scene = _scene(lights=False, environment=False)
    rays = _hits(scene, 5000, seed=4)
    reference, vertex = _both(scene, rays)
    assert float(vertex.contribution.abs().max()) == 0.0
    assert torch.allclose(vertex.next_direction, reference.next_direction, rtol=0, atol=1e-12)
    assert torch.allclose(vertex.next_weight, reference.next_weight, rtol=1e-12, atol=1e-12)


@needs_kernels
def test_the_compiled_wavefront_agrees_with_the_pytorch_loop_within_monte_carlo_error():
    """Every pixel of a render by the compiled wavefront (``surface_walk``) z-tested against
    the general PyTorch loop: emission and environment MIS, textures, roulette, shadow rays."""
    scene = _scene()
    h = w = 24
    theta = torch.linspace(-0.35, 0.35, w, dtype=F64)
    ty, tx = torch.meshgrid(theta, theta, indexing="ij")
    direction = torch.stack([tx, torch.full_like(tx, 1.0), ty - 0.6], -1)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    origin = torch.tensor([0.0, -3.5, 2.0], dtype=F64).expand(h, w, 3)
    rays = Rays(origin.contiguous(), direction.contiguous())
    kwargs = dict(spp=1024, max_depth=4, russian_roulette_depth=1, progress=False, num_threads=1)
    fast = path_trace(scene, rays, seed=1, **kwargs)
    with native.disabled():
        slow = path_trace(scene, rays, seed=2, **kwargs)
    assert (fast.stats["wavefront"], slow.stats["wavefront"]) == ("native surfaces", "pytorch")
    z = (fast.rgb - slow.rgb) / (fast.rgb_error**2 + slow.rgb_error**2).clamp_min(1e-30).sqrt()
    z = z[(fast.rgb_error > 0) & (slow.rgb_error > 0)]
    assert z.numel() > 0.8 * 3 * h * w  # pixels that see a surface
    image_z = float(z.sum() / math.sqrt(z.numel()))
    assert abs(image_z) < 4.0, image_z
    assert float((z.abs() > 3).double().mean()) < 0.02
    assert 0.8 < float(z.std()) < 1.25, float(z.std())


@needs_kernels
def test_the_kernels_checker_is_the_checker_texture():
    """A scene of :class:`CheckerTexture` albedos (cell boundaries through the meshes, negative
    coordinates): the compiled wavefront's own checker gives the vertices the same values as
    the texture's PyTorch code passed in as per-hit albedos, from the same seed."""
    from nerf.reference import surface_walk
    from nerf.scene.procedural import CheckerTexture

    scene = _scene()
    for k, scale in ((0, 2.5), (3, 5.0)):
        texture = CheckerTexture((0.85, 0.8, 0.7), (0.1, 0.2, 0.45), scale)
        scene.surfaces[k].material.albedo = texture
    scene = Scene(surfaces=scene.surfaces, lights=scene.lights, environment=scene.environment)
    assert native_surfaces.python_textures(scene) == []
    origin, direction, t, _normal, surface, _u = _hits(scene, 20000, seed=5)
    face = scene.intersector.embree_faces(origin, direction)
    n = origin.shape[0]
    throughput = torch.rand(n, 3, dtype=F64, generator=torch.Generator().manual_seed(6))
    index, radiance = torch.arange(n), torch.zeros(n, 3, dtype=F64)
    t, face, rows = native_surfaces.hits(
        scene, origin, direction, throughput, torch.zeros(n, dtype=F64), index, face, radiance
    )
    albedo = surface_walk._albedo(scene, origin[rows], direction[rows], t[rows], face[rows])
    assert {tuple(a) for a in albedo[surface[rows] == 0].tolist()} == {
        (0.85, 0.8, 0.7), (0.1, 0.2, 0.45),
    }  # fmt: skip
    args = (scene, rows, origin, direction, throughput, index, t, face)
    own = native_surfaces.scatter(*args, None, 7, 1e-5, True)
    given = native_surfaces.scatter(*args, albedo, 7, 1e-5, True)
    for a, b in zip(own[0] + own[1], given[0] + given[1], strict=True):
        assert torch.equal(a, b)
    assert own[0][0].shape[0] > 0.3 * rows.numel() and own[1][0].shape[0] > 0.3 * rows.numel()


@pytest.mark.parametrize("backend", ["embree", "triangle"])
def test_every_intersector_backend_finds_the_brute_force_hits(backend):
    """The Embree and trimesh-triangle backends against the brute-force Möller–Trumbore test:
    the same first faces and distances (the triangle backend needs ``rtree``)."""
    if backend == "embree" and not embree_available():
        pytest.skip("embreex is not installed")
    if backend == "triangle":
        pytest.importorskip("rtree", reason="trimesh's triangle backend needs rtree")
    surfaces = _scene().surfaces
    g = torch.Generator().manual_seed(8)
    origin = (torch.rand(3000, 3, generator=g, dtype=F64) - 0.5) * 6.0
    direction = torch.nn.functional.normalize(torch.randn(3000, 3, generator=g, dtype=F64), dim=-1)
    exact = MeshIntersector(surfaces, backend="torch").intersect(origin, direction)
    found = MeshIntersector(surfaces, backend=backend).intersect(origin, direction)
    assert 0.1 < float(exact.hit.double().mean()) < 0.9
    agree = found.face == exact.face
    assert float(agree.double().mean()) > 0.995  # ties on shared edges may pick either face
    both = agree & exact.hit
    assert torch.allclose(found.t[both], exact.t[both], rtol=1e-9, atol=1e-9)


@needs_kernels
def test_the_compiled_first_hits_are_the_pytorch_ones():
    """``MeshIntersector.intersect`` with the kernels (the rays converted to Embree's frame and
    the hits completed in C) gives exactly what it gives without them: the same faces,
    distances, normals and surfaces, misses and grazing rays included."""
    if not embree_available():
        pytest.skip("embreex is not installed")
    intersector = MeshIntersector(_scene().surfaces, backend="embree")
    g = torch.Generator().manual_seed(9)
    origin = (torch.rand(5000, 3, generator=g, dtype=F64) - 0.5) * 6.0
    direction = torch.nn.functional.normalize(torch.randn(5000, 3, generator=g, dtype=F64), dim=-1)
    # Rays along a face's plane: Embree may report the face, the plane gives no distance.
    v0, normal = intersector.triangles[:40, 0], intersector.face_normals[:40]
    along = torch.nn.functional.normalize(torch.linalg.cross(normal, torch.randn(40, 3, dtype=F64)))
    origin = torch.cat([origin, v0 - 2.0 * along])
    direction = torch.cat([direction, along])
    compiled = intersector.intersect(origin, direction)
    with native.disabled():
        assert not native_surfaces.available()
        reference = intersector.intersect(origin, direction)
    assert 0.1 < float(compiled.hit.double().mean()) < 0.9
    for name in ("t", "hit", "face", "normal", "surface"):
        assert torch.equal(getattr(compiled, name), getattr(reference, name)), name


def _media_scene(gs, lights=True):
    """Overlapping homogeneous media of Henyey-Greenstein asymmetries ``gs`` under a point
    light, a sun, an area light and a sky (``lights=False``: none of them)."""
    media = [
        HomogeneousMedium(0.2, 1.0 + k, g=g, bbox=((-1.0 - 0.1 * k,) * 3, (1.0,) * 3))
        for k, g in enumerate(gs)
    ]
    lamp = trimesh.creation.box(extents=(0.5, 0.5, 0.05))
    lamp.apply_translation((0.0, 0.0, 2.0))
    emitter = Surface(lamp, Material("diffuse", albedo=(0.5,) * 3, emission=(4.0, 3.5, 3.0)))
    point = [PointLight((1.0, 1.5, 1.2), (2.0, 1.8, 1.5)), DirectionalLight((0.3, 0.2, -1.0), 2.0)]
    sky = EnvironmentLight("gradient", top=(0.6, 0.7, 0.9), bottom=(0.1, 0.1, 0.05))
    if not lights:
        return Scene(media=media)
    return Scene(media=media, surfaces=[emitter], lights=point, environment=sky)


@needs_kernels
@pytest.mark.parametrize("gs,lights", [((0.4,), True), ((0.6, -0.3, 1e-5), True), ((-0.7,), False)])
def test_the_medium_vertex_kernel_is_the_pytorch_vertex(gs, lights):
    """From the same uniform numbers, ``nerf_medium_vertex`` gives the light samples (with the
    phase function and the MIS weights) of ``vertices.light_samples`` and the continuations of
    ``Scene.phase_sample``, for one lobe or a mixture, every light group, and no lights."""
    scene = _media_scene(gs, lights)
    assert native_surfaces.medium_vertex_applies(scene)
    g = torch.Generator().manual_seed(5)
    n, m = 20000, len(gs)
    points = (torch.rand(n, 3, generator=g, dtype=F64) - 0.5) * 1.8
    wo = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)
    weights = torch.rand(n, m, generator=g, dtype=F64)
    weights = weights / weights.sum(-1, keepdim=True)
    u_light = torch.rand(n, 4, generator=g, dtype=F64) if lights else None
    u_phase = torch.rand(n, 3, generator=g, dtype=F64)
    light_wi, distance, contribution, wi, pdf = native_surfaces.medium_vertex(
        scene, points, wo, weights, u_light, u_phase
    )
    ref_wi, ref_pdf = scene.phase_sample(weights, wo, u_phase)
    assert torch.allclose(wi, ref_wi, rtol=0, atol=1e-12)
    assert torch.allclose(pdf, ref_pdf, rtol=1e-11, atol=0)
    if m > 1:  # every lobe was sampled
        cdf = torch.cumsum(weights, -1)
        lobes = (u_phase[:, 2:3] >= cdf).sum(-1).clamp_max(m - 1)
        assert set(lobes.tolist()) == set(range(m))
    if not lights:
        assert float(contribution.abs().max()) == 0.0
        return

    def phase_eval(w):
        p = scene.phase_eval(weights, wo, w)
        return p[:, None].expand(-1, 3), p

    ref = light_samples(scene, points, phase_eval, u_light)
    n_groups = len(scene.light_groups())
    assert set((u_light[:, 0] * n_groups).long().tolist()) == set(range(n_groups))
    assert torch.allclose(light_wi, ref[0], rtol=0, atol=1e-12)
    assert torch.equal(torch.isinf(distance), torch.isinf(ref[1]))
    finite = torch.isfinite(ref[1])
    assert torch.allclose(distance[finite], ref[1][finite], rtol=1e-12, atol=0)
    assert torch.allclose(contribution, ref[2], rtol=1e-10, atol=1e-14)
    assert float((ref[2] > 0).any(-1).double().mean()) > 0.5


@needs_kernels
@pytest.mark.parametrize("medium", ["homogeneous", "grid"])
def test_the_compiled_medium_vertices_render_the_pytorch_image(medium):
    """A path-traced view of a scattering medium with the kernels' medium vertices and without
    them: the same uniform numbers in the same order (the light sample's, the shadow rays'
    ratio tracking through a grid, the phase function's), so the same image up to rounding."""
    scene = _media_scene((0.5,))
    if medium == "grid":
        g = torch.Generator().manual_seed(6)
        density = 1.5 * torch.rand(9, 9, 9, generator=g, dtype=F64)
        cloud = GridMedium(density, ((-1.0,) * 3, (1.0,) * 3), albedo=(0.9, 0.8, 0.7), g=0.3)
        scene = Scene(
            media=[cloud], surfaces=scene.surfaces, lights=scene.lights,
            environment=scene.environment,
        )  # fmt: skip
        assert not scene.has_analytic_optical_depth  # the shadow rays draw numbers
    origin = torch.tensor([0.0, -4.0, 0.3], dtype=F64).expand(600, 3)
    target = torch.stack(
        [torch.linspace(-0.9, 0.9, 600, dtype=F64), torch.zeros(600, dtype=F64),
         torch.linspace(-0.5, 0.5, 600, dtype=F64)], -1,
    )  # fmt: skip
    rays = Rays(origin.contiguous(), torch.nn.functional.normalize(target - origin, dim=-1))
    compiled = path_trace(scene, rays, spp=8, seed=3, progress=False)
    original = native_surfaces.medium_vertex_applies
    try:
        native_surfaces.medium_vertex_applies = lambda scene: False
        reference = path_trace(scene, rays, spp=8, seed=3, progress=False)
    finally:
        native_surfaces.medium_vertex_applies = original
    assert float(reference.rgb.mean()) > 0.05
    assert torch.allclose(compiled.rgb, reference.rgb, rtol=1e-9, atol=1e-12)


@needs_kernels
def test_embree_called_from_c_finds_embreexs_faces(monkeypatch):
    """The intersector's own Embree scene, traced from compiled code (``native_embree``), gives
    the faces embreex's loop gives for the same rays in Embree's frame: every one, misses
    included, from outside and inside the meshes; with it switched off (``NERF_EMBREE_DIRECT=0``)
    or the kernels off, embreex traces them."""
    if not embree_available():
        pytest.skip("embreex is not installed")
    intersector = MeshIntersector(_scene().surfaces, backend="embree")
    if native_embree._library() is not None:  # embreex's wheel ships Embree 4: it must be used
        assert intersector._direct is not None
    if intersector._direct is None:
        pytest.skip("embreex's Embree 4 library is not available to the kernels")
    g = torch.Generator().manual_seed(10)
    origin = (torch.rand(20000, 3, generator=g, dtype=F64) - 0.5) * 5.0
    direction = torch.nn.functional.normalize(torch.randn(20000, 3, generator=g, dtype=F64), dim=-1)
    rays = native_surfaces.embree_rays(intersector, origin.contiguous(), direction.contiguous())
    array = rays.numpy()
    expected = torch.from_numpy(intersector._embree.scene.run(array[:, :3], array[:, 3:]))
    found = intersector.embree_faces_in_frame(rays)
    assert 0.2 < float((found >= 0).double().mean()) < 0.9
    assert torch.equal(found, expected.to(torch.int64))
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        intersector._direct.faces(rays[:, :3])
    with native.disabled():
        assert torch.equal(intersector.embree_faces_in_frame(rays), found)
    monkeypatch.setenv("NERF_EMBREE_DIRECT", "0")
    switched_off = MeshIntersector(_scene().surfaces, backend="embree")
    assert switched_off._direct is None
    assert torch.equal(switched_off.embree_faces_in_frame(rays), found)
