"""Config schema and strict loading: errors name the file, the key and the nearest valid key."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import textwrap
from pathlib import Path

import pytest
import torch
from conftest import REPO

from nerf.config import (
    Config,
    ConfigError,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from nerf.fields import PAPER_NERF_PARAMETERS, NeRFField
from nerf.train.state import build_fields

TRAIN_CONFIGS = sorted((REPO / "configs" / "train").glob("*.yaml"))


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.yaml"
    path.write_text(textwrap.dedent(text))
    return path


def _schema_classes(cls=Config):
    yield cls
    for f in dataclasses.fields(cls):
        hint = inspect.get_annotations(cls, eval_str=True)[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _schema_classes(hint)


def test_every_config_field_has_a_docstring():
    for cls in _schema_classes():
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
        body = tree.body[0].body
        documented = {
            node.target.id
            for node, after in itertools.pairwise(body)
            if isinstance(node, ast.AnnAssign)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        }
        missing = {f.name for f in dataclasses.fields(cls)} - documented
        assert not missing, f"{cls.__name__} fields without a docstring: {missing}"


@pytest.mark.parametrize("path", TRAIN_CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_load_and_round_trip(path, tmp_path):
    config = load_config(path)
    save_config(config, tmp_path / "resolved.yaml")
    assert load_config(tmp_path / "resolved.yaml") == config


def test_shipped_configs_exist():
    assert {p.stem for p in TRAIN_CONFIGS} >= {"paper", "cpu", "smoke"}


def test_paper_config_is_the_paper_network():
    config = load_config(REPO / "configs" / "train" / "paper.yaml")
    coarse, fine = build_fields(config)
    for net in (coarse, fine):
        assert isinstance(net, NeRFField)
        assert sum(p.numel() for p in net.parameters()) == PAPER_NERF_PARAMETERS
    assert (config.render.n_coarse, config.render.n_fine) == (64, 128)
    assert (config.optimiser.lr, config.schedule.lr_final) == (5e-4, 5e-5)
    assert config.sampling.rays_per_batch == 1024


def test_build_fields_is_seeded_by_the_config():
    config = config_from_dict({"field": {"mlp": {"depth": 2, "width": 8, "skips": []}}})
    torch.manual_seed(config.seed)
    a, _ = build_fields(config)
    torch.manual_seed(config.seed)
    b, _ = build_fields(config)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_unknown_key_names_file_key_and_nearest_sibling(tmp_path):
    path = _write(
        tmp_path,
        """
        optimiser:
          lr_init: 1.0e-3
    """,
    )
    with pytest.raises(ConfigError) as error:
        load_config(path)
    message = str(error.value)
    assert str(path) in message and "'optimiser.lr_init'" in message
    assert "did you mean 'optimiser.lr'" in message
    assert "\n" not in message


def test_unknown_key_suggests_the_section_it_belongs_to(tmp_path):
    path = _write(tmp_path, "train:\n  lr: 0.01\n")
    with pytest.raises(ConfigError, match=r"'train\.lr'.*did you mean 'optimiser\.lr'"):
        load_config(path)


def test_unknown_nested_key_and_section(tmp_path):
    with pytest.raises(ConfigError, match=r"'field\.mlp\.widht'.*'field\.mlp\.width'"):
        load_config(_write(tmp_path, "field:\n  mlp:\n    widht: 64\n"))
    with pytest.raises(ConfigError, match=r"unknown key 'rendr'.*did you mean 'render'"):
        load_config(_write(tmp_path, "rendr:\n  n_coarse: 8\n"))


@pytest.mark.parametrize(
    ("text", "key", "expected"),
    [
        ("train:\n  max_steps: many\n", "train.max_steps", "int or null"),
        ("train:\n  max_steps: 2.5\n", "train.max_steps", "int or null"),
        ("train:\n  bf16: 1\n", "train.bf16", "bool"),
        ("seed: true\n", "seed", "int"),
        ("render:\n  n_coarse: [1]\n", "render.n_coarse", "int"),
        ("data: /some/path\n", "data", "mapping"),
        ("optimiser:\n  betas: 0.9\n", "optimiser.betas", "list of float"),
        ("field:\n  mlp:\n    skips: [a]\n", "field.mlp.skips[0]", "expects int, got str 'a'"),
        ("eval:\n  background: 3\n", "eval.background", "str or a list of float"),
        ("optimiser:\n  lr: .inf\n", "optimiser.lr", "finite"),
    ],
)
def test_wrong_type_names_key_file_and_type(tmp_path, text, key, expected):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as error:
        load_config(path)
    message = str(error.value)
    assert str(path) in message and f"'{key}'" in message and expected in message


def test_numbers_are_converted_where_unambiguous(tmp_path):
    # PyYAML reads 5e-4 (no dot) as a string; ints are fine for floats.
    config = load_config(_write(tmp_path, "optimiser:\n  lr: 5e-4\nrender:\n  near: 2\n"))
    assert config.optimiser.lr == 5e-4 and isinstance(config.render.near, float)


def test_invalid_value_names_section_and_file(tmp_path):
    path = _write(tmp_path, "render:\n  near: 5.0\n  far: 1.0\n")
    with pytest.raises(ConfigError, match=r"run\.yaml: invalid value in 'render': need 0 <= near"):
        load_config(path)
    with pytest.raises(ConfigError, match="set max_steps or max_seconds"):
        load_config(_write(tmp_path, "train:\n  max_steps: null\n  max_seconds: null\n"))


def test_unknown_field_kind_suggests_a_registered_one(tmp_path):
    with pytest.raises(ConfigError, match=r"'field\.kind' has unknown value 'mpl'.*'mlp'"):
        load_config(_write(tmp_path, "field:\n  kind: mpl\n"))


def test_malformed_yaml_gives_the_line(tmp_path):
    path = _write(tmp_path, "render:\n  n_coarse: 8\n  near: [1, 2\n")
    with pytest.raises(ConfigError, match=r"run\.yaml: malformed YAML at line \d+"):
        load_config(path)


def test_missing_file_and_non_mapping(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "absent.yaml")
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(_write(tmp_path, "- 1\n- 2\n"))


def test_overrides_apply_in_order_with_yaml_values(tmp_path):
    path = _write(tmp_path, "train:\n  max_steps: 10\n")
    config = load_config(
        path,
        [
            "train.max_steps=20",
            "train.max_seconds=1e2",
            "render.background=[0.5, 0.5, 0.5]",
            "render.scene_aabb=null",
            "field.mlp.skips=[]",
            "data.path=/data/lego",
            "train.max_steps=30",
        ],
    )
    assert config.train.max_steps == 30 and config.train.max_seconds == 100.0
    assert config.render.background == [0.5, 0.5, 0.5]
    assert config.field.mlp.skips == [] and config.data.path == "/data/lego"
    # untouched keys keep the file's or the default value
    assert config.render.n_coarse == Config().render.n_coarse


@pytest.mark.parametrize(
    ("override", "pattern"),
    [
        ("optimiser.lrr=1", r"override 'optimiser\.lrr=1'.*did you mean 'optimiser\.lr'"),
        ("train.max_steps", r"expected key\.sub=value"),
        ("seed.x=1", r"'seed' is not a section"),
        ("train.max_steps=abc", r"'train\.max_steps' expects int or null, got str 'abc'"),
    ],
)
def test_bad_overrides(tmp_path, override, pattern):
    path = _write(tmp_path, "seed: 1\n")
    with pytest.raises(ConfigError, match=pattern):
        load_config(path, [override])


def test_resolved_config_round_trips_exactly(tmp_path):
    tree = apply_overrides(
        {},
        [
            "seed=7",
            "render.background=random",
            "optimiser.grad_clip=0.5",
            "field.mlp.width=48",
            "eval.background=[0, 0, 1]",
        ],
    )
    config = config_from_dict(tree)
    save_config(config, tmp_path / "config.yaml")
    again = load_config(tmp_path / "config.yaml")
    assert again == config
    assert config_to_dict(again)["eval"]["background"] == [0.0, 0.0, 1.0]
    assert not list(tmp_path.glob(".*tmp"))  # no temporary left by the atomic write


@pytest.mark.parametrize(
    ("legacy", "kernel"),
    [
        ("fused: false", "module"),
        ("fused: true\n    tiled: always", "amx"),
        ("tiled: never", "native"),
        ("fused: true\n    tiled: auto", "auto"),
        ("fused: false\n    kernel: torch", "torch"),
    ],
)
def test_configs_of_older_runs_load_with_the_kernel_they_selected(tmp_path, legacy, kernel):
    """Run folders written before field.mlp.kernel hold fused / tiled: they still load."""
    path = tmp_path / "config.yaml"
    path.write_text(f"field:\n  mlp:\n    {legacy}\n    width: 64\n")
    config = load_config(path)
    assert config.field.mlp.kernel == kernel and config.field.mlp.width == 64
    assert "fused" not in config_to_dict(config)["field"]["mlp"]


def test_old_kernel_keys_with_bad_values_are_errors(tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text("field:\n  mlp:\n    tiled: sometimes\n")
    with pytest.raises(ConfigError, match=r"field\.mlp\.kernel"):
        load_config(path)


def test_bf16_auto_means_where_the_cpu_multiplies_bf16_natively(tmp_path):
    from nerf.runtime import native_bf16

    assert load_config("cpu").train.bf16 is native_bf16()  # the preset says auto
    path = tmp_path / "config.yaml"
    path.write_text("train: {bf16: auto, max_steps: 1}\n")
    config = load_config(path)
    assert config.train.bf16 is native_bf16()
    assert config_to_dict(config)["train"]["bf16"] is native_bf16()  # the run records a bool
    path.write_text("train: {bf16: sometimes}\n")
    with pytest.raises(ConfigError, match=r"'train\.bf16' must be true, false or auto"):
        load_config(path)
