import dataclasses

import pytest

from pipeline.errors import RecipeError
from pipeline.recipes import RECIPES_DIR, dump_config, load_recipe, load_saved, parse_overrides
from spslam.config import (
    RENAMED,
    CheckpointConfig,
    Config,
    ConfigError,
    LearningRates,
    MeshConfig,
    VolumeConfig,
    to_dict,
)


def test_base_is_the_paper_defaults():
    assert load_recipe("base") == Config()


@pytest.mark.parametrize("name", sorted(p.stem for p in RECIPES_DIR.glob("*.yaml")))
def test_every_recipe_loads(name):
    load_recipe(name)


def test_inheritance_and_dataset_values():
    tum = load_recipe("tum")
    assert tum.tracking.iters == 6 and tum.mapping.iters == 30
    assert load_recipe("7scenes").mapping.iters == 30
    assert load_recipe("7scenes").ingest.format == "7scenes"
    assert load_recipe("replica").tracking.iters == 4


def test_overrides_and_types():
    cfg = load_recipe("base", ["tracking.iters=3", "volume.fusion=true", "loss.rgb=5"])
    assert cfg.tracking.iters == 3 and cfg.volume.fusion is True and cfg.loss.rgb == 5.0
    assert parse_overrides(["a.b.c=x"]) == {"a": {"b": {"c": "x"}}}


def test_unknown_key_is_an_error(tmp_path):
    with pytest.raises(RecipeError, match="unknown config key 'tracking.iterz'"):
        load_recipe("base", ["tracking.iterz=3"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("inherit: base\nvolume:\n  voxelsize: 0.05\n")
    with pytest.raises(RecipeError, match="bad.yaml.*volume.voxelsize"):
        load_recipe(str(bad))


def test_wrong_type_and_unparsable(tmp_path):
    with pytest.raises(RecipeError, match="expected int"):
        load_recipe("base", ["tracking.iters=many"])
    bad = tmp_path / "broken.yaml"
    bad.write_text("volume: [unclosed\n")
    with pytest.raises(RecipeError, match="broken.yaml: cannot parse"):
        load_recipe(str(bad))
    with pytest.raises(RecipeError, match="no such recipe"):
        load_recipe("nonexistent")


def test_resolved_config_round_trip(tmp_path):
    cfg = load_recipe("tum", ["seed=7"])
    p = tmp_path / "config.yaml"
    p.write_text(dump_config(cfg))
    assert load_saved(p) == cfg


@pytest.mark.parametrize("name", sorted(p.stem for p in RECIPES_DIR.glob("*.yaml")))
def test_saved_config_round_trip_is_exact(tmp_path, name):
    """Stage keys hash the config as JSON, so a saved-and-reloaded config must serialise to the
    same JSON (an int default on a float field would change the key and rerun stages)."""
    import json

    from pipeline.recipes import dump_config, load_recipe, load_saved
    from spslam.config import to_dict

    cfg = load_recipe(name)
    path = tmp_path / "config.yaml"
    path.write_text(dump_config(cfg))
    assert json.dumps(to_dict(load_saved(path)), sort_keys=True) == \
        json.dumps(to_dict(cfg), sort_keys=True)


@pytest.mark.parametrize("item, needle", [
    ("volume.voxel_size=-0.04", "volume.voxel_size: must be > 0"),
    ("volume.voxel_size=0", "volume.voxel_size: must be > 0"),
    ("tracking.iters=-3", "tracking.iters: must be >= 0"),
    ("mapping.pixels=0", "mapping.pixels: must be >= 1"),
    ("mapping.heldout_every=1", "mapping.heldout_every: must be >= 0 and not 1"),
    ("refine.lr_final=1.5", "refine.lr_final: must be in [0, 1]"),
    ("slam.checkpoint.every=0", "slam.checkpoint.every: must be >= 1"),
    ("texture.min_cos=2", "texture.min_cos: must be in [-1, 1]"),
    ("ingest.end=-2", "ingest.end: must be >= -1"),
    ("device=tpu", "device: must be one of cpu, cuda, cuda:N; got 'tpu'"),
    ("decoder.point_input=bogus", "decoder.point_input: must be one of none, world, periodic"),
])
def test_out_of_range_and_unknown_choices_name_the_key_and_the_allowed(item, needle):
    with pytest.raises(RecipeError) as e:
        load_recipe("base", [item])
    assert needle in str(e.value)


@pytest.mark.parametrize("old, new", sorted(RENAMED.items()))
def test_a_renamed_key_is_an_error_naming_the_new_one(old, new, tmp_path):
    with pytest.raises(RecipeError) as e:
        load_recipe("base", [f"{old}=1"])
    assert f"config key '{old}' is now '{new}'" in str(e.value)
    assert "\n" not in str(e.value)
    section, key = old.split(".")
    path = tmp_path / "old.yaml"
    path.write_text(f"inherit: base\n{section}:\n  {key}: 1\n")
    with pytest.raises(RecipeError, match=f"is now '{new}'"):
        load_recipe(str(path))
    value = to_dict(Config())  # the new key exists, with the old one's default
    for part in new.split("."):
        value = value[part]
    assert load_recipe("base", [f"{new}={str(value).lower()}"]) == load_recipe("base")


def test_shared_sections_keep_their_own_defaults():
    cfg = Config()
    assert cfg.mapping.lr == LearningRates() and cfg.refine.lr == LearningRates(pose=0.0005)
    assert cfg.slam.checkpoint == cfg.refine.checkpoint == CheckpointConfig()
    cfg = load_recipe("base", ["refine.lr.pose=0.002", "slam.checkpoint.keep=5"])
    assert cfg.refine.lr.pose == 0.002 and cfg.mapping.lr.pose == 0.001
    assert cfg.slam.checkpoint.keep == 5 and cfg.refine.checkpoint.keep == 2
    # a partial section keeps the field's own defaults, not the sub-config class's
    cfg = load_recipe("base", ["refine.lr.embed=0.003"])
    assert cfg.refine.lr == LearningRates(embed=0.003, pose=0.0005)


def test_a_config_built_directly_is_checked_too():
    with pytest.raises(ConfigError, match="MeshConfig.cull: must be one of frustum"):
        MeshConfig(cull="nope")
    with pytest.raises(ConfigError, match="MappingConfig.every: must be >= 1; got 0"):
        dataclasses.replace(Config().mapping, every=0)
    with pytest.raises(ConfigError, match="LearningRates.pose: must be >= 0"):
        LearningRates(pose=-1.0)
    voxel = VolumeConfig(voxel_size=1).voxel_size  # an int on a float field is widened
    assert isinstance(voxel, float) and voxel == 1.0


def test_every_default_is_within_its_range():
    from spslam.config import from_dict, to_dict

    assert from_dict(to_dict(Config())) == Config()


def test_a_value_then_a_key_below_it_is_an_error():
    with pytest.raises(RecipeError, match="'tracking' was set to a value, not a section"):
        parse_overrides(["tracking=5", "tracking.iters=3"])
    with pytest.raises(RecipeError, match="tracking: expected a mapping"):
        load_recipe("base", ["tracking.iters=3", "tracking=5"])


def test_a_binary_recipe_is_one_error(tmp_path):
    bad = tmp_path / "bin.yaml"
    bad.write_bytes(bytes(range(256)))
    with pytest.raises(RecipeError, match="bin.yaml: cannot parse recipe"):
        load_recipe(str(bad))


@pytest.mark.parametrize("device", ["cpu", "cuda", "cuda:0", "cuda:12"])
def test_every_torch_device_spelling_is_accepted(device):
    assert load_recipe("base", [f"device={device}"]).device == device
