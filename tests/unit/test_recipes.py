import pytest

from pipeline.errors import RecipeError
from pipeline.recipes import RECIPES_DIR, dump_config, load_recipe, load_saved, parse_overrides
from spslam.config import Config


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
    ("mapping.holdout_every=1", "mapping.holdout_every: must be >= 0 and not 1"),
    ("texture.min_cos=2", "texture.min_cos: must be in [-1, 1]"),
    ("ingest.end=-2", "ingest.end: must be >= -1"),
    ("device=tpu", "device: must be one of cpu, cuda, cuda:N; got 'tpu'"),
    ("decoder.point_input=bogus", "decoder.point_input: must be one of none, world, periodic"),
])
def test_out_of_range_and_unknown_choices_name_the_key_and_the_allowed(item, needle):
    with pytest.raises(RecipeError) as e:
        load_recipe("base", [item])
    assert needle in str(e.value)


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
