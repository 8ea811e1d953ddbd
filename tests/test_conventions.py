"""One home per shared fact: categories, stable seeds, label-set names and the stages' options, checked against
every copy that must agree with them (JSON schemas, stored streams, the recipe schema)."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from contactart_data.conventions.categories import CATEGORIES, check_category
from contactart_data.conventions.labelsets import object_set_name, parse_set_name, pointcloud_set_name
from contactart_data.conventions.seeds import stable_rng, stable_seed, stable_unit
from contactart_data.errors import ContactArtError, StoreError
from contactart_data.store.schema import load_json_schema


def _category_enums(node, where=""):
    """Every `enum` in a JSON schema that lists object categories (contains 'laptop')."""
    if isinstance(node, dict):
        if "laptop" in node.get("enum", []):
            yield where, node["enum"]
        for key, value in node.items():
            yield from _category_enums(value, f"{where}/{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _category_enums(value, f"{where}/{i}")


def test_json_schema_category_enums_equal_the_tuple():
    from importlib.resources import files

    found = []
    for path in sorted((files("contactart_data") / "schemas").iterdir()):
        if path.name.endswith(".json"):
            for where, enum in _category_enums(json.loads(path.read_text())):
                found.append(path.name)
                assert tuple(enum) == CATEGORIES, (path.name, where, enum)
    # root attrs, episode attrs, asset meta and recipe each carry the list
    assert {"root_attrs.schema.json", "episode_attrs.schema.json", "asset_meta.schema.json",
            "recipe.schema.json"} <= set(found), found
    with pytest.raises(StoreError, match="unknown category 'toaster'; known: laptop, drawer"):
        check_category("toaster", StoreError)


def test_stable_seeds_keep_the_stored_streams():
    """The values the record, label, split and render streams had before they moved here (computed with the
    removed `derive_seed`, `_stable_seed`, `split_unit` and `view_rng` at commit 5d9049e): changing a formula
    would change every stored dataset."""
    assert stable_seed(0, "laptop", "instance", 3) == 435484179
    assert stable_seed(7, "microwave-0001", "scripted", 2) == 604489573
    assert stable_seed("laptop-00042-scripted-e000", "0", "stereo", 1024) == 1908052141
    assert stable_unit(0, "laptop-00042") == 0.6624650490835194
    assert stable_unit(5, "drawer-12345") == 0.5653849588041485
    assert stable_rng(0, "laptop-00042-scripted-e000", 3, "camera").integers(0, 2**62, 3).tolist() == [
        3640280154095225440, 2549262171591224383, 194851377662386054]
    assert 0 <= stable_seed("x") < 2**31 and 0.0 <= stable_unit("x") < 1.0


def test_surface_sample_seed_depends_on_the_whole_asset_id():
    from contactart_data.label.stage import surface_sample_seed

    ids = [f"microwave-{i:04d}" for i in range(50)]
    # schema 1 (kept for old stores): the first 8 bytes only, the same seed for every microwave
    assert {surface_sample_seed(a, 1) for a in ids} == {1919117677}
    # schema 2: one seed per instance, and still one seed for every episode of an instance
    assert len({surface_sample_seed(a, 2) for a in ids}) == len(ids)
    assert surface_sample_seed("microwave-0007", 2) == surface_sample_seed("microwave-0007", 2)


def test_label_set_names_round_trip():
    for view, depth, points, threshold in [("0", "stereo", 1024, 0.005), ("12", "clean", 7, 0.0125)]:
        name = pointcloud_set_name(view, depth, points, threshold)
        got = parse_set_name(name)
        assert (got.kind, got.view, got.depth, got.points) == ("pointcloud", view, depth, points)
        assert got.threshold == pytest.approx(threshold) and pointcloud_set_name(
            got.view, got.depth, got.points, got.threshold) == name
    assert pointcloud_set_name("3", "stereo", 1024, 0.005) == "pc_v3_stereo_n1024_t5mm"  # stored names
    assert object_set_name(0.005, "auto") == "object_sauto_t5mm"
    for samples in ("auto", 4096):
        got = parse_set_name(object_set_name(0.01, samples))
        assert (got.kind, got.surface_samples, got.threshold) == ("object_contact", samples, pytest.approx(0.01))
    with pytest.raises(ContactArtError, match="not a label-set name: 'pc_v0'"):
        parse_set_name("pc_v0")


def _options_classes():
    from contactart_data.label.stage import LabelOptions
    from contactart_data.record.stage import RecordOptions
    from contactart_data.render.stage import RenderOptions

    # (recipe section, dataclass, fields set elsewhere in the recipe)
    return [("record", RecordOptions, {"seed"}), ("render", RenderOptions, set()), ("label", LabelOptions, set())]


@pytest.mark.parametrize("section", ["record", "render", "label"])
def test_recipe_schema_lists_every_option(section):
    import jsonschema

    schema = load_json_schema("recipe.schema.json")
    _, cls, elsewhere = next(c for c in _options_classes() if c[0] == section)
    fields = {f.name for f in dataclasses.fields(cls)} - elsewhere
    assert set(schema["properties"][section]["properties"]) == fields
    # Every default is a value the schema accepts.
    defaults = {f.name: f.default for f in dataclasses.fields(cls) if f.name in fields and f.default is not None}
    recipe = {"name": "x", "assets": {"categories": ["laptop"]}, "record": {}, section: defaults}
    jsonschema.validate(recipe, schema)


def test_recipe_sections_build_the_options():
    from contactart_data.recipe.run import RecipeError, stage_options
    from contactart_data.record.stage import RecordOptions
    from contactart_data.render.stage import RenderOptions

    rec = stage_options(RecordOptions, {"fps": 5, "episodes_per_instance": 2}, "record", seed=3)
    assert rec == RecordOptions(fps=5.0, episodes_per_instance=2, seed=3) and isinstance(rec.fps, float)
    render = stage_options(RenderOptions, {"stereo_matcher": "d415", "save_ir": True, "randomise": False}, "render")
    assert (render.stereo_matcher, render.save_ir, render.randomise) == ("d415", True, False)
    with pytest.raises(RecipeError, match="unknown key render.viewz"):
        stage_options(RenderOptions, {"viewz": 2}, "render")
    with pytest.raises(ContactArtError, match=r"^views= must be >= 0, got -1$"):
        stage_options(RenderOptions, {"views": -1}, "render")


@pytest.mark.parametrize("section,bad,message", [
    ("record", {"operator": "teleop"}, "unknown operator='teleop'"),
    ("record", {"fps": 300.0}, r"need 0 < fps= <= sim_hz=, got fps=300.0 and sim_hz=240.0"),
    ("record", {"operator": "video"}, r"operator='video' needs input="),
    ("label", {"threshold": 0.0}, r"threshold= must be > 0 m"),
    ("label", {"depth": "lidar"}, r"depth= must be stereo, clean or both"),
    ("render", {"shader": "toon"}, r"unknown shader='toon'"),
])
def test_options_errors_name_the_python_parameter(section, bad, message):
    _, cls, _ = next(c for c in _options_classes() if c[0] == section)
    with pytest.raises(ContactArtError, match=message):
        cls(**bad).check()


def test_one_clipping_range():
    from contactart_data.conventions.camera import FAR, NEAR
    from contactart_data.render.cameras import Camera

    assert (NEAR, FAR) == (0.05, 20.0)
    defaults = {f.name: f.default for f in dataclasses.fields(Camera)}
    assert (defaults["near"], defaults["far"]) == (NEAR, FAR)


def test_stable_rng_matches_numpy_seed_sequence():
    import zlib

    a = stable_rng(5, "ep", 2, "stereo").random(4)
    b = np.random.default_rng([5, zlib.crc32(b"ep"), 2, zlib.crc32(b"stereo")]).random(4)
    assert np.array_equal(a, b)


def test_set_dotted_is_shared_by_recipes_and_model_configs(tmp_path):
    from contactart_data.conventions.overrides import set_dotted
    from contactart_data.model.config import ConfigError, load_config
    from contactart_data.recipe.run import RecipeError, load_recipe

    values = {"a": {"b": 1}, "c": 2}
    set_dotted(values, "a.x.y=[1, 2]")
    set_dotted(values, "c.d=on")
    assert values == {"a": {"b": 1, "x": {"y": [1, 2]}}, "c": {"d": True}}
    repo = Path(__file__).resolve().parents[1]
    recipe, model = repo / "recipes" / "quickstart.yaml", repo / "recipes" / "model" / "estimator.yaml"
    for load, error in ((load_recipe, RecipeError), (load_config, ConfigError)):
        with pytest.raises(error, match="use key.subkey=value"):
            load(recipe if load is load_recipe else model, ["record.fps"])
        with pytest.raises(error, match="not valid YAML"):
            load(recipe if load is load_recipe else model, ["train.steps=[1"])
    # PyYAML (YAML 1.1) reads 3e-4 as a string; a --set value of that shape is the float it spells
    set_dotted(values, "e=3e-4")
    set_dotted(values, "f=-1.5E+2")
    set_dotted(values, "g=3e")
    assert values["e"] == 3e-4 and values["f"] == -150.0 and values["g"] == "3e"


def test_model_config_checks_number_and_flag_types():
    """A model config value of the wrong type fails naming its key (not deep in check()); YAML's ints and
    exponent strings become the float field's float; an optional field takes null."""
    from contactart_data.model.config import ConfigError, load_config

    model = Path(__file__).resolve().parents[1] / "recipes" / "model" / "contact.yaml"
    cfg = load_config(model, ["hand.lr_trans=3e-4", "hand.lr=1", "contact.radius=null"])
    assert cfg.hand.lr_trans == 3e-4 and isinstance(cfg.hand.lr, float) and cfg.contact.radius is None
    for bad, message in (("hand.lr_trans=abc", "hand.lr_trans: expected a number, got 'abc'"),
                         ("train.steps=1.5", "train.steps: expected an integer, got 1.5"),
                         ("hand.iters=true", "hand.iters: expected an integer, got True"),
                         ("contact.hand_feature=1", "contact.hand_feature: expected true or false, got 1"),
                         ("hand.lr=null", "hand.lr: expected a number, got None")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config(model, [bad])
