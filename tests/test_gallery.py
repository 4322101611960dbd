"""nerf-gallery: a tiny version of every figure, checked for what the figures claim (direct light
is no brighter than path tracing, the reference is less noisy than the equal-time renders, the
relMSE values are the renders' own), and the folder, the page and the command-line contract."""

from __future__ import annotations

import json
import math
import re
import shutil

import pytest
import torch

from nerf import reference as ref
from nerf.cli import gallery_main
from nerf.gallery import FIGURES, SIZES, GalleryContext, make_gallery
from nerf.gallery.equal_time import (
    REFERENCE_FACTOR,
    extend_reference,
    pool_rounds,
    render_for_seconds,
)
from nerf.gallery.lighting import direct_vs_path
from nerf.gallery.tracking import REFERENCE_TRACKING, TRACKERS
from nerf.io import read_image
from nerf.metrics import RELATIVE_MSE_EPSILON, relative_mse

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def gallery(tmp_path_factory):
    """The quick gallery of every figure: ``(folder, {name: Figure})``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        out = tmp_path_factory.mktemp("gallery") / "out"
        figures = make_gallery(out, quick=True, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out, {figure.name: figure for figure in figures}


def _row(figure, render):
    (row,) = [r for r in figure.table if r["render"] == render]
    return row


def test_direct_illumination_is_darker_than_path_tracing_within_monte_carlo_error(gallery):
    _, figures = gallery
    figure = figures["direct-vs-path"]
    direct, path = figure.renders["direct"], figure.renders["path"]
    n = direct.rgb[..., 0].numel()
    # Per channel, the image means and the standard error of their difference.
    difference = (path.rgb - direct.rgb).reshape(-1, 3).mean(0)
    stderr = (direct.rgb_error.square() + path.rgb_error.square()).reshape(-1, 3).sum(0).sqrt() / n
    assert bool((stderr > 0).all())
    z = difference / stderr
    assert bool((z > -4.0).all()), z  # direct <= path in expectation, in every channel
    # ... and the extra bounces add light that is well above the noise (the scene has floors
    # and walls to bounce from).
    assert float(difference.sum() / stderr.square().sum().sqrt()) > 3.0
    assert _row(figure, "direct illumination")["max_depth"] == 1
    assert _row(figure, "path tracing")["max_depth"] > 1
    assert _row(figure, "path tracing")["spp"] == 16  # the lecture's


def _result(samples: torch.Tensor, seconds: float = 1.0) -> ref.RenderResult:
    """A render of ``samples (n_rays, spp, 3)`` the way path_trace reduces them."""
    n_rays, spp, _ = samples.shape
    mean = samples.mean(1)
    variance = (samples.square().mean(1) - mean.square()).clamp_min(0) * spp / max(spp - 1, 1)
    stats = {"seconds": seconds, "trace_seconds": seconds, "paths": n_rays * spp}
    zeros = torch.zeros(n_rays, dtype=torch.float64)
    return ref.RenderResult(mean, zeros, zeros, samples[:, 0], (variance / spp).sqrt(), stats)


def test_pooled_rounds_are_the_render_of_all_their_samples():
    generator = torch.Generator().manual_seed(0)
    samples = torch.rand(50, 8, 3, generator=generator, dtype=torch.float64) ** 3
    split = [1, 3, 4]
    parts = torch.split(samples, split, dim=1)
    pooled = pool_rounds([_result(p) for p in parts], split)
    whole = _result(samples)
    assert torch.allclose(pooled.rgb, whole.rgb, rtol=1e-12)
    assert torch.allclose(pooled.rgb_error, whole.rgb_error, rtol=1e-10)
    assert pooled.stats["paths"] == 50 * 8 and pooled.stats["rounds"] == 3


def test_rounds_fill_the_time_budget_of_a_renderer_with_latency():
    def render(spp, index):  # 1 s of latency plus 0.5 s per sample per pixel
        return _result(torch.ones(4, spp, 3, dtype=torch.float64), seconds=1.0 + 0.5 * spp)

    pooled, rounds = render_for_seconds(render, 10.0, first_spp=2)
    # 2 spp (2 s); 8 s left at 1 s/spp as seen so far: 8 spp (5 s); the line through both
    # rounds is exact: (3 s - 1 s) / 0.5 = 4 spp (3 s); nothing left.
    assert [r["spp"] for r in rounds] == [2, 8, 4]
    assert pooled.stats["trace_seconds"] == pytest.approx(10.0)
    _, rounds = render_for_seconds(render, 10.0, first_spp=12)
    assert [r["spp"] for r in rounds] == [12]  # 7 s; a second round might not fit in 3 s
    _, rounds = render_for_seconds(render, 0.1, first_spp=1)
    assert [r["spp"] for r in rounds] == [1, 1]  # over budget, but a standard error needs 2


def test_a_figure_is_reproducible_from_its_seed():
    def render(seed):
        context = GalleryContext(SIZES["quick"], seed=seed, progress=False)
        return direct_vs_path(context).renders["path"].rgb

    first = render(3)
    assert torch.equal(first, render(3))
    assert not torch.equal(first, render(4))


def test_media_figure_reports_its_own_monte_carlo_error(gallery):
    _, figures = gallery
    figure = figures["media-and-surfaces"]
    image = figure.renders["path"]
    row = _row(figure, "path tracing + volume rendering")
    assert row["spp"] == 50  # the lecture's
    assert bool(torch.isfinite(image.rgb).all()) and bool((image.rgb >= 0).all())
    own = image.rgb_error.square() / (image.rgb.square() + RELATIVE_MSE_EPSILON)
    assert math.isclose(row["relmse_own_variance"], float(own.mean()), rel_tol=1e-12)
    # 50 paths through a scattering cloud leave noise, but far less than the signal.
    assert 0.0 < row["relmse_own_variance"] < 1.0


def test_trackers_are_scored_against_a_less_noisy_reference(gallery):
    _, figures = gallery
    figure = figures["tracking"]
    reference = figure.renders["reference"]
    reference_row = _row(figure, f"reference ({REFERENCE_TRACKING})")
    own = reference_row["relmse_own_variance"]
    assert math.isfinite(own) and own > 0
    for tracker in TRACKERS:
        result, row = figure.renders[tracker], _row(figure, tracker)
        assert row["spp"] >= 2 and row["spp"] < reference_row["spp"]
        value = float(relative_mse(result.rgb, reference.rgb))
        assert math.isfinite(value) and value > 0
        assert math.isclose(row["relmse"], value, rel_tol=1e-12)
        # The reference's own error is below every equal-time render's, per pixel on average too.
        assert own < row["relmse"], (tracker, own, row["relmse"])
        assert float(reference.rgb_error.mean()) < float(result.rgb_error.mean()), tracker
        assert math.isfinite(row["relmse_expected_from_stderr"])
    assert figure.settings["sigma_t_rgb_scale"][0] != figure.settings["sigma_t_rgb_scale"][2]


def test_guided_and_unguided_renders_agree_and_are_scored_against_the_reference(gallery):
    _, figures = gallery
    figure = figures["guiding"]
    reference, guided, unguided = (figure.renders[k] for k in ("reference", "guided", "unguided"))
    assert _row(figure, "guided")["learned_cells"] > 0  # the main round was guided
    # (That guided and unguided renders agree is tested where it can be, at a fixed spp:
    # tests/test_reference_guiding.py. Here the spp follows the clock and a quick guided render
    # is a few dozen heavy-tailed samples a pixel, too few for its own standard error.)
    assert guided.rgb.shape == unguided.rgb.shape == reference.rgb.shape
    reference_row = _row(figure, "reference (unguided)")
    for label in ("unguided", "guided"):
        row = _row(figure, label)
        value = float(relative_mse(figure.renders[label].rgb, reference.rgb))
        assert math.isclose(row["relmse"], value, rel_tol=1e-12)
        assert reference_row["relmse_own_variance"] < row["relmse"]
    assert _row(figure, "guided")["gain_at_equal_time"] > 0


def test_the_page_shows_every_png_and_the_record_holds_the_run(gallery):
    out, figures = gallery
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs
    html = (out / "index.html").read_text()
    markdown = (out / "index.md").read_text()
    linked_html = set(re.findall(r'src="([^"]+)"', html))
    linked_md = set(re.findall(r"\]\(([^)]+\.png)\)", markdown))
    assert linked_html == set(pngs) == linked_md
    for name, figure in figures.items():
        assert f'id="{name}"' in html and f"## {figure.title}" in markdown
    image = read_image(out / "direct-vs-path-path.png")
    size = SIZES["quick"].surface_resolution
    assert image.shape == (size, size, 3)
    record = json.loads((out / "gallery.json").read_text())
    assert record["size"] == "quick" and record["seed"] == 0
    assert record["sizes"]["tracker_seconds"] == SIZES["quick"].tracker_seconds
    assert record["environment"]["torch"] == torch.__version__
    assert [f["name"] for f in record["figures"]] == list(FIGURES)
    for entry in record["figures"]:
        assert entry["seconds"] > 0 and entry["table"]
        assert all((out / panel["file"]).is_file() for panel in entry["panels"])
    relmse = _row(figures["tracking"], "delta")["relmse"]
    assert f"{relmse:.4g}" in html  # the numbers are on the page
    assert not list(out.parent.glob(".*"))  # no temporaries left beside the folder


def test_overwrite_with_some_figures_replaces_the_folder_whole(gallery, tmp_path):
    source, _ = gallery
    out = tmp_path / "copy"
    shutil.copytree(source, out)
    status = gallery_main(
        [str(out), "--quick", "--quiet", "--overwrite", "--figures", "direct-vs-path"]
    )
    assert status == 0
    assert sorted(p.name for p in out.glob("*.png")) == [
        "direct-vs-path-direct.png",
        "direct-vs-path-indirect.png",
        "direct-vs-path-path.png",
    ]
    html = (out / "index.html").read_text()
    assert 'id="direct-vs-path"' in html and 'id="tracking"' not in html


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--figures", "trackin"], "no figure 'trackin' (did you mean 'tracking'?)"),
        (["--figures", ","], "--figures names no figure"),
        (["--threads", "0"], "--threads must be >= 1"),
        ([], "is not empty; --overwrite replaces it"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, arguments, message):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    status = gallery_main([str(out), "--quick", "--quiet", *arguments])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("nerf-gallery: error: ") and err.count("\n") == 1, err
    assert message in err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    assert gallery_main([str(out), "--quick", "--quiet", "--overwrite"]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert out.read_text() == "x"


def _constant_render(value: float, spp: int, seconds: float) -> ref.RenderResult:
    rgb = torch.full((2, 2, 3), value, dtype=torch.float64)
    stats = {"seconds": seconds, "trace_seconds": seconds, "paths": 4 * spp}
    return ref.RenderResult(
        rgb, torch.ones(2, 2), torch.ones(2, 2), torch.zeros(2, 2, 3), torch.zeros_like(rgb), stats
    )


def test_the_reference_grows_with_what_the_budget_buys():
    calls = []

    def render(spp):
        calls.append(spp)
        return _constant_render(2.0, spp, 0.1 * spp)

    reference = _constant_render(1.0, 10, 1.0)  # 0.1 s a sample per pixel
    # A 0.2 s budget buys 2 spp at the reference's rate: 10 spp is already 4x that.
    assert extend_reference(render, reference, 10, 0.2) == (reference, 10) and not calls
    # A 2 s budget buys 20: the reference grows to 80 spp, a 70-spp round pooled in.
    pooled, spp = extend_reference(render, reference, 10, 2.0)
    assert calls == [70] and spp == REFERENCE_FACTOR * 20 == 80
    expected = torch.full((2, 2, 3), (10 * 1.0 + 70 * 2.0) / 80, dtype=torch.float64)
    torch.testing.assert_close(pooled.rgb, expected)
