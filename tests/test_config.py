"""Configs: every experiment config loads, overrides are checked, classes parse."""

from pathlib import Path

import pytest

from panrecon_jax.config import class_registry, config_to_dict, load_config
from panrecon_jax.data.classes import ClassRegistry

CONFIGS = sorted(p for p in (Path(__file__).parents[1] / "configs").glob("*.py"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_config_loads_with_all_groups_and_valid_classes(path):
    c = load_config(str(path))
    for group in ("data", "perception", "field", "train", "association", "eval", "export"):
        assert group in c, f"{path.name} lacks the {group} group"
    reg = class_registry(c)
    assert reg.num_classes >= 2
    assert config_to_dict(c)["name"] == c.name


def test_misspelt_override_is_an_error_naming_the_key():
    with pytest.raises(KeyError, match="train.stepz"):
        load_config("configs/smoke.py", {"train.stepz": 3})
    c = load_config("configs/smoke.py", {"train.steps": 3})
    assert c.train.steps == 3


def test_parameterised_config_takes_its_argument():
    assert load_config("configs/scannet.py:scene0011_00").data.scene == "scene0011_00"


def test_class_specs_round_trip_and_prompt_mapping():
    reg = ClassRegistry.from_specs(["wall|wall|stuff", "sofa|sofa. couch|thing|1,2,3"])
    assert reg.id_of("sofa") == 2 and reg.class_of_prompt("couch") == 2
    assert reg.class_of_prompt("a red couch") == 2 and reg.class_of_prompt("dog") == 0
    assert list(reg.thing_mask()) == [False, False, True]
    assert ClassRegistry.from_specs(reg.to_specs()) == reg
    assert ClassRegistry.from_json(reg.to_json()) == reg


@pytest.mark.parametrize("specs,match", [
    ([], "empty"),
    (["a|a|thing", "a|b|thing"], "duplicate class"),
    (["a|x|thing", "b|x|thing"], "more than one class"),
    (["a|x|maybe"], "thing or stuff"),
])
def test_bad_class_lists_are_clear_errors(specs, match):
    with pytest.raises(ValueError, match=match):
        ClassRegistry.from_specs(specs)
