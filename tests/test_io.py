"""Contracts of nerf.io: transfer curve, lossless/bounded-error round trips, errors, atomicity."""

from __future__ import annotations

import math

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from nerf.io import (
    ImageReadError,
    ImageWriteError,
    apply_colormap,
    atomic,
    image_grid,
    linear_to_srgb,
    read_depth_exr,
    read_image,
    save_video_or_gif,
    srgb_to_linear,
    video,
    write_depth_exr,
    write_image,
)


def _rand(shape, seed=0) -> torch.Tensor:
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed))


def _leftovers(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


# ---- sRGB -------------------------------------------------------------------------------------


def test_srgb_known_values():
    lin = torch.tensor([0.0, 0.0031308, 0.5, 0.18, 1.0], dtype=torch.float64)
    enc = linear_to_srgb(lin)
    # 12.92 * 0.0031308; 1.055 * 0.5 ** (1 / 2.4) - 0.055; 18 % grey; white.
    expected = torch.tensor([0.0, 0.04044994, 0.73535698, 0.46135612, 1.0], dtype=torch.float64)
    torch.testing.assert_close(enc, expected, atol=1e-8, rtol=0)
    dec = srgb_to_linear(torch.tensor([0.5, 0.04045, 1.0], dtype=torch.float64))
    torch.testing.assert_close(
        dec,
        torch.tensor([0.21404114, 0.04045 / 12.92, 1.0], dtype=torch.float64),
        atol=1e-8,
        rtol=0,
    )


def test_srgb_round_trip_and_numpy():
    x = torch.linspace(-0.1, 1.5, 4001, dtype=torch.float64)
    torch.testing.assert_close(srgb_to_linear(linear_to_srgb(x)), x, atol=1e-12, rtol=0)
    torch.testing.assert_close(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12, rtol=0)
    arr = np.linspace(0, 1, 11, dtype=np.float32)
    out = linear_to_srgb(arr)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    np.testing.assert_allclose(srgb_to_linear(out), arr, atol=1e-6)


def test_srgb_is_continuous_monotonic_with_finite_gradients():
    x = torch.linspace(-0.05, 1.05, 2001, dtype=torch.float64, requires_grad=True)
    y = linear_to_srgb(x)
    assert torch.all(torch.diff(y) > 0)
    (grad,) = torch.autograd.grad(srgb_to_linear(y).sum(), x)
    assert torch.isfinite(grad).all()
    # The two pieces meet: the jump at the knee is below 1e-7 on both curves.
    knee = torch.tensor([0.0031308, 0.0031308 + 1e-12], dtype=torch.float64)
    assert abs(float(torch.diff(linear_to_srgb(knee)))) < 1e-7


# ---- read / write round trips ------------------------------------------------------------------


def test_png8_round_trip_error_within_half_step(tmp_path):
    image = _rand((13, 21, 3))
    write_image(tmp_path / "a.png", image)
    back = read_image(tmp_path / "a.png")
    assert back.shape == (13, 21, 3) and back.dtype == torch.float32
    assert (back - image).abs().max() <= 0.5 / 255 + 1e-6
    # Quantisation is rounding: values exactly on a step come back exactly.
    steps = torch.arange(256, dtype=torch.float32).reshape(16, 16, 1).expand(16, 16, 3) / 255
    write_image(tmp_path / "steps.png", steps)
    torch.testing.assert_close(read_image(tmp_path / "steps.png"), steps, atol=1e-6, rtol=0)


def test_png16_round_trip(tmp_path):
    image = _rand((9, 7, 3), seed=1)
    write_image(tmp_path / "a.png", image, bit_depth=16)
    back = read_image(tmp_path / "a.png")
    assert (back - image).abs().max() <= 0.5 / 65535 + 1e-7
    inp = oiio.ImageInput.open(str(tmp_path / "a.png"))
    assert str(inp.spec().format) == "uint16"
    inp.close()


def test_png_clips_out_of_range(tmp_path):
    image = torch.tensor([[[-0.5, 0.5, 1.7]]])
    write_image(tmp_path / "c.png", image)
    torch.testing.assert_close(
        read_image(tmp_path / "c.png"), torch.tensor([[[0.0, 128 / 255, 1.0]]]), atol=1e-6, rtol=0
    )


def test_rgba_straight_alpha_preserved(tmp_path):
    rgba = _rand((8, 10, 4), seed=2)
    rgba[0, 0] = torch.tensor([1.0, 0.2, 0.6, 0.0])  # colour under zero alpha must survive
    rgba[0, 1, 3] = 1 / 255
    write_image(tmp_path / "rgba.png", rgba)
    back = read_image(tmp_path / "rgba.png")
    assert back.shape == (8, 10, 4)
    assert (back - rgba).abs().max() <= 0.5 / 255 + 1e-6


def test_exr_float32_exact_and_half(tmp_path):
    image = torch.randn(6, 5, 4, generator=torch.Generator().manual_seed(3)) * 100
    image[0, 0, 0] = float("inf")
    write_image(tmp_path / "f.exr", image)
    assert torch.equal(read_image(tmp_path / "f.exr"), image)
    write_image(tmp_path / "h.exr", image[..., :3], bit_depth=16)
    half = image[..., :3].to(torch.float16).to(torch.float32)
    assert torch.equal(read_image(tmp_path / "h.exr"), half)


def test_jpeg_read(tmp_path):
    yy, xx = torch.meshgrid(torch.linspace(0, 1, 32), torch.linspace(0, 1, 40), indexing="ij")
    image = torch.stack([xx, yy, 0.5 * torch.ones_like(xx)], -1)
    write_image(tmp_path / "a.jpg", image)
    back = read_image(tmp_path / "a.jpg")
    assert back.shape == (32, 40, 3)
    assert (back - image).abs().mean() < 0.01


def test_single_channel_png_and_depth_exr(tmp_path):
    gray = _rand((5, 6))
    write_image(tmp_path / "g.png", gray)
    with pytest.raises(ImageReadError, match=r"g\.png.*1 channels"):
        read_image(tmp_path / "g.png")
    depth = torch.rand(7, 9, dtype=torch.float64) * 10
    depth[0, 0] = float("inf")
    write_depth_exr(tmp_path / "d.exr", depth)
    inp = oiio.ImageInput.open(str(tmp_path / "d.exr"))
    assert tuple(inp.spec().channelnames) == ("Z",) and str(inp.spec().format) == "float"
    inp.close()
    back = read_depth_exr(tmp_path / "d.exr")
    assert back.shape == (7, 9) and torch.equal(back, depth.float())
    assert torch.equal(read_depth_exr(tmp_path / "d.exr", channel="Z"), back)
    write_depth_exr(tmp_path / "e.exr", depth[..., None], channel="depth")
    with pytest.raises(ImageReadError, match="no channel 'Z'"):
        read_depth_exr(tmp_path / "e.exr", channel="Z")


# ---- read errors ------------------------------------------------------------------------------


def test_missing_file_raises_with_path(tmp_path):
    path = tmp_path / "nope.png"
    with pytest.raises(ImageReadError, match="no such file") as info:
        read_image(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("truncate", [False, True])
def test_corrupt_file_raises_with_path_and_clears_oiio_error(tmp_path, truncate):
    path = tmp_path / "bad.png"
    if truncate:
        write_image(tmp_path / "good.png", _rand((64, 64, 3)))
        data = (tmp_path / "good.png").read_bytes()
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes(b"this is not a png" * 20)
    with pytest.raises(ImageReadError, match="corrupt") as info:
        read_image(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert oiio.geterror() == ""  # the global error state was cleared


def test_directory_is_not_an_image(tmp_path):
    with pytest.raises(ImageReadError, match="not a regular file"):
        read_image(tmp_path)


# ---- write errors and atomicity ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "image", "kwargs", "message"),
    [
        ("a.png", torch.zeros(4, 4, 2), {}, "2 channels"),
        ("a.jpg", torch.zeros(4, 4, 4), {}, "4 channels"),
        ("a.png", torch.zeros(4, 4, 3), {"bit_depth": 32}, "bit_depth"),
        ("a.exr", torch.zeros(4, 4, 3), {"bit_depth": 8}, "bit_depth"),
        ("a.tif", torch.zeros(4, 4, 3), {}, "extension"),
        ("a.png", torch.zeros(4, 4, 3, dtype=torch.uint8), {}, "float"),
        ("a.png", torch.zeros(2, 4, 4, 3), {}, r"\(H, W\)"),
        ("a.png", torch.full((4, 4, 3), float("nan")), {}, "NaN"),
    ],
)
def test_write_rejects_bad_input_and_keeps_old_file(tmp_path, name, image, kwargs, message):
    path = tmp_path / name
    path.write_bytes(b"old content")
    with pytest.raises(ValueError, match=message):
        write_image(path, image, **kwargs)
    assert path.read_bytes() == b"old content"
    assert _leftovers(tmp_path) == []


def test_encoder_failure_keeps_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "a.png"
    write_image(path, torch.zeros(4, 4, 3))
    old = path.read_bytes()
    real_write = oiio.ImageOutput.write_image
    temps_seen = []

    def half_write_then_fail(self, pixels):
        real_write(self, pixels[: pixels.shape[0] // 2])  # leaves a partial temp file behind
        temps_seen.extend(_leftovers(tmp_path))
        return False

    monkeypatch.setattr(oiio.ImageOutput, "write_image", half_write_then_fail)
    with pytest.raises(ImageWriteError, match=r"a\.png.*encoder failed"):
        write_image(path, torch.ones(8, 8, 3))
    monkeypatch.undo()
    assert len(temps_seen) == 1 and temps_seen[0].endswith(".png")
    assert path.read_bytes() == old
    assert _leftovers(tmp_path) == []


def test_failed_replace_keeps_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "a.exr"
    write_image(path, torch.zeros(4, 4, 3))
    old = path.read_bytes()

    def refuse(src, dst):
        raise PermissionError("simulated: destination locked")

    monkeypatch.setattr(atomic.os, "replace", refuse)
    with pytest.raises(ImageWriteError, match="destination locked"):
        write_image(path, torch.ones(4, 4, 3))
    assert path.read_bytes() == old
    assert _leftovers(tmp_path) == []


def test_missing_folder_raises(tmp_path):
    with pytest.raises(ImageWriteError, match="missing"):
        write_image(tmp_path / "no" / "a.png", torch.zeros(2, 2, 3))


# ---- animations -------------------------------------------------------------------------------


def _frames(n=4, h=12, w=16) -> torch.Tensor:
    values = torch.linspace(0, 1, n).view(n, 1, 1, 1)
    return values.expand(n, h, w, 3).clone()


def test_gif_frames_and_timing(tmp_path):
    image_module = pytest.importorskip("PIL.Image")
    frames = _frames()
    out = save_video_or_gif(tmp_path / "a.gif", frames, fps=20)
    assert out == tmp_path / "a.gif" and _leftovers(tmp_path) == []
    with image_module.open(out) as gif:
        assert gif.n_frames == 4 and gif.size == (16, 12)
        assert gif.info.get("loop") == 0
        for index in range(4):
            gif.seek(index)
            assert gif.info["duration"] == 50
            rgb = np.asarray(gif.convert("RGB"), dtype=np.float64) / 255
            assert abs(rgb.mean() - index / 3) < 2 / 255


def test_mp4_without_encoder_falls_back_to_gif(tmp_path, monkeypatch):
    monkeypatch.setattr(video, "_mp4_available", lambda: False)
    with pytest.warns(UserWarning, match="MP4"):
        out = save_video_or_gif(tmp_path / "v.mp4", list(_frames(2)))
    assert out == tmp_path / "v.gif" and out.is_file() and not (tmp_path / "v.mp4").exists()


def test_gif_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        save_video_or_gif(tmp_path / "a.gif", torch.zeros(2, 4, 4))
    with pytest.raises(ValueError, match="empty"):
        save_video_or_gif(tmp_path / "a.gif", [])
    with pytest.raises(ValueError, match="fps"):
        save_video_or_gif(tmp_path / "a.gif", _frames(), fps=0)


# ---- colour maps ------------------------------------------------------------------------------


def _luminance(rgb: torch.Tensor) -> torch.Tensor:
    return rgb @ torch.tensor([0.2126, 0.7152, 0.0722])


def test_colormap_endpoints_and_inferno_monotonic_luminance():
    u = torch.linspace(0, 1, 1001)
    inferno = apply_colormap(u, "inferno", normalize=False)
    assert inferno.shape == (1001, 3) and inferno.dtype == torch.float32
    assert inferno[0].max() < 0.02  # black
    assert inferno[-1, 0] > 0.95 and inferno[-1, 1] > 0.95  # pale yellow
    # matplotlib's map is a 256-entry table: luminance never falls and rises over every entry.
    assert torch.all(torch.diff(_luminance(inferno)) >= 0)
    assert torch.all(torch.diff(_luminance(inferno[::4])) > 0)
    turbo = apply_colormap(u, "turbo", normalize=False)
    assert turbo[0, 2] > turbo[0, 0] and turbo[0, 2] > turbo[0, 1]  # dark blue
    assert turbo[-1, 0] > 5 * turbo[-1, 1]  # dark red
    assert turbo[500, 1] > 0.9  # green-yellow in the middle
    assert turbo.min() >= 0.0 and turbo.max() <= 1.0


@pytest.mark.parametrize("name", ["turbo", "inferno"])
def test_colormap_is_matplotlibs(name):
    matplotlib = pytest.importorskip("matplotlib")
    u = np.linspace(0, 1, 512)
    reference = matplotlib.colormaps[name](u)[:, :3]
    ours = apply_colormap(torch.from_numpy(u), name, normalize=False).numpy()
    assert np.abs(ours - reference).max() < 1e-6


def test_colormap_normalisation_and_non_finite():
    depth = torch.tensor([[2.0, 4.0], [6.0, float("inf")]])
    auto = apply_colormap(depth, "inferno")
    assert auto.shape == (2, 2, 3)
    torch.testing.assert_close(
        auto[0, 0], apply_colormap(torch.tensor(0.0), "inferno", normalize=False)
    )
    torch.testing.assert_close(
        auto[1, 0], apply_colormap(torch.tensor(1.0), "inferno", normalize=False)
    )
    assert torch.equal(auto[1, 1], torch.zeros(3))  # inf: black, and ignored by the range
    fixed = apply_colormap(depth, "inferno", vmin=0.0, vmax=8.0)
    torch.testing.assert_close(
        fixed[0, 1], apply_colormap(torch.tensor(0.5), "inferno", normalize=False)
    )
    constant = apply_colormap(torch.full((3, 3), 7.0), "turbo")
    assert torch.allclose(constant, constant[0, 0])
    with pytest.raises(ValueError, match="unknown colormap"):
        apply_colormap(depth, "jet")
    with pytest.raises(ValueError, match="normalize"):
        apply_colormap(depth, normalize=False, vmax=1.0)


# ---- grids ------------------------------------------------------------------------------------


def test_image_grid_layout_and_placement():
    h, w, pad = 3, 4, 2
    images = [torch.full((h, w, 3), float(i) / 10) for i in range(5)]
    grid = image_grid(images, ncols=3, pad=pad, pad_value=1.0)
    assert grid.shape == (pad + 2 * (h + pad), pad + 3 * (w + pad), 3)
    for i in range(5):
        top, left = pad + (i // 3) * (h + pad), pad + (i % 3) * (w + pad)
        assert torch.equal(grid[top : top + h, left : left + w], images[i])
    # Padding and the empty sixth cell hold pad_value: count the non-image pixels.
    assert (grid == 1.0).all(dim=-1).sum() == grid.shape[0] * grid.shape[1] - 5 * h * w
    # A stacked tensor works the same, and ncols beyond N shrinks to N.
    assert torch.equal(image_grid(torch.stack(images), ncols=3, pad=pad), grid)
    assert image_grid(images[:2], ncols=8, pad=0).shape == (h, 2 * w, 3)


def test_image_grid_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"image 1 is \(3, 5, 3\)"):
        image_grid([torch.zeros(3, 4, 3), torch.zeros(3, 5, 3)], ncols=2)
    with pytest.raises(ValueError, match="at least one"):
        image_grid([], ncols=1)


def test_write_image_accepts_grid_of_colormaps(tmp_path):
    error = torch.linspace(0, 1, 20).view(4, 5)
    grid = image_grid([apply_colormap(error, "inferno"), apply_colormap(error, "turbo")], ncols=2)
    write_image(tmp_path / "grid.png", grid)
    back = read_image(tmp_path / "grid.png")
    assert back.shape == grid.shape and (back - grid).abs().max() <= 0.5 / 255 + 1e-6
    assert math.isclose(float(back[0, 0, 0]), 1.0)
