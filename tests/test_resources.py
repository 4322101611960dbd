"""Presets by name: the same files as configs/, found from any folder, with clear errors."""

from __future__ import annotations

import pytest
from conftest import REPO

from nerf.config import load_config
from nerf.errors import ConfigError, SceneError
from nerf.resources import find_preset, preset_names
from nerf.scene.description import load_scene_description


@pytest.mark.parametrize("kind", ["train", "scenes"])
def test_presets_are_the_files_of_configs(kind):
    on_disk = sorted(p.stem for p in (REPO / "configs" / kind).glob("*.yaml"))
    assert preset_names(kind) == on_disk and on_disk
    for name in on_disk:
        found = find_preset(name, kind)
        assert found.read_bytes() == (REPO / "configs" / kind / f"{name}.yaml").read_bytes()
        assert find_preset(f"{name}.yaml", kind) == found


def test_a_file_in_the_current_folder_wins_over_a_preset(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fast.yaml").write_text("seed: 7\ntrain: {max_steps: 3}\n")
    assert load_config("fast.yaml").seed == 7
    assert load_config("fast").field.kind == "grid"  # the bare name is still the preset


def test_presets_load_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_config("smoke", ["train.max_steps=2"]).train.max_steps == 2
    assert load_scene_description("tiny").name == "tiny"


def test_an_unknown_name_lists_the_presets():
    with pytest.raises(
        ConfigError, match=r"fastt: no such config file or config preset \(presets: cpu, fast"
    ):
        load_config("fastt")
    with pytest.raises(
        SceneError,
        match=r"blobb: no such scene file or scene preset \(presets: [a-z_, ]*\bblob, cloud",
    ):
        load_scene_description("blobb")
    with pytest.raises(ConfigError, match=r"no such config file$"):
        load_config("some/folder/fast.yaml")
