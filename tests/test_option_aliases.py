"""The neighbourhood's options moved under `--pipeline.model.neighbourhood.*` and six speed
switches became `--pipeline.model.accel`: the old flags, dotted overrides and config.yml files keep
working for one release, and a removed switch fails in one line naming its replacement."""

from __future__ import annotations

import dataclasses

import pytest
import tyro
import yaml
from nerfstudio.configs.method_configs import AnnotatedBaseConfigUnion

from method_configs.stars_gs import stars_gs_trainer_config
from stars_gs_ns.model.stars_gs import StarsGSModelConfig
from stars_gs_ns.neighbourhood.strategy import NeighbourhoodConfig
from stars_gs_ns.training.launch import with_option
from stars_gs_ns.utils import safe_config
from stars_gs_ns.utils.legacy_options import LEGACY_OPTIONS, REMOVED_SPEED_OPTIONS


def _parse(*args):
    return tyro.cli(AnnotatedBaseConfigUnion, args=["stars-gs", *args]).pipeline.model


def test_old_and_new_flags_set_the_same_nested_options():
    new = _parse("--pipeline.model.neighbourhood.mode", "depth-normal", "--pipeline.model.neighbourhood.k", "7",
                 "--pipeline.model.neighbourhood.lambda-max", "0.5", "--pipeline.model.neighbourhood.start", "11",
                 "--pipeline.model.accel", "eager")
    old = _parse("--pipeline.model.neighbourhood", "depth-normal", "--pipeline.model.nbr-k", "7",
                 "--pipeline.model.nbr-lambda-max", "0.5", "--pipeline.model.nbr-start-step", "11",
                 "--pipeline.model.accel", "eager")
    want = dataclasses.replace(NeighbourhoodConfig(), mode="depth-normal", k=7, lambda_max=0.5, start=11)
    assert new.neighbourhood == old.neighbourhood == want
    assert new.accel == old.accel == "eager"
    assert _parse().neighbourhood == NeighbourhoodConfig() and _parse().accel == "auto"


def test_every_old_flat_option_is_a_field_of_the_nested_config():
    fields = {f.name for f in dataclasses.fields(NeighbourhoodConfig)}
    assert set(LEGACY_OPTIONS.values()) <= fields
    for old, new in LEGACY_OPTIONS.items():
        value = {"radius_from": "diagonal", "loss_reduction": "sum", "modulation": "False"}.get(new, "3")
        model = _parse(f"--pipeline.model.{old.replace('_', '-')}", value)
        got = getattr(model.neighbourhood, new)
        assert got != getattr(NeighbourhoodConfig(), new) and str(got) in (value, value + ".0"), old


@pytest.mark.parametrize("switch", REMOVED_SPEED_OPTIONS)
def test_a_removed_speed_switch_names_accel(switch, capsys):
    with pytest.raises(SystemExit):
        _parse(f"--pipeline.model.{switch.replace('_', '-')}", "False")
    assert "--pipeline.model.accel" in capsys.readouterr().err.replace("│", "").replace("\n", "").replace(" ", "")


def test_dotted_overrides_with_old_names_reach_the_nested_options():
    before = stars_gs_trainer_config()
    config = with_option(before, "pipeline.model.nbr_lambda_max", 0.25)
    config = with_option(config, "pipeline.model.neighbourhood", "off")
    config = with_option(config, "pipeline.model.neighbourhood.k", 5)
    assert (config.pipeline.model.neighbourhood.lambda_max, config.pipeline.model.neighbourhood.mode,
            config.pipeline.model.neighbourhood.k) == (0.25, "off", 5)
    assert before.pipeline.model.neighbourhood == stars_gs_trainer_config().pipeline.model.neighbourhood  # a new config
    with pytest.raises(ValueError, match="accel"):
        with_option(config, "pipeline.model.nbr_triton", False)
    with pytest.raises(AttributeError, match="no option"):
        with_option(config, "pipeline.model.nbr_nonsense", 1)
    with pytest.raises(ValueError, match="takes int"):
        with_option(config, "pipeline.model.neighbourhood.k", "five")
    # the config checks its own values: a replace runs its __post_init__
    with pytest.raises(ValueError, match="max_gaussians 0: must be an integer >= 1"):
        with_option(config, "pipeline.model.max_gaussians", 0)


def _old_style_yaml() -> str:
    """A model config dumped the way a run with the flat names wrote it: flat nbr_* entries."""
    state = {k: v for k, v in vars(StarsGSModelConfig()).items()
             if k not in ("neighbourhood", "accel", "removed_speed_switch")}
    state.update(neighbourhood="depth-normal", nbr_k=9, nbr_lambda_max=0.2, nbr_rebuild_every=50,
                 nbr_compile=False, nbr_spatial_order=True)
    old = object.__new__(StarsGSModelConfig)
    object.__setattr__(old, "__dict__", state)
    text = yaml.dump(old)
    assert "nbr_k: 9" in text and "NeighbourhoodConfig" not in text
    return text


@pytest.mark.parametrize("loader", ["nerfstudio", "stars-gs"])
def test_an_old_config_yml_loads_into_the_nested_options(loader):
    text = _old_style_yaml()
    cfg = yaml.load(text, Loader=yaml.Loader if loader == "nerfstudio" else safe_config.TrustedConfigLoader)
    assert isinstance(cfg, StarsGSModelConfig)
    assert cfg.neighbourhood == dataclasses.replace(NeighbourhoodConfig(), mode="depth-normal", k=9, lambda_max=0.2,
                                                    rebuild_every=50)
    assert cfg.accel == "auto" and not any(k.startswith("nbr_") for k in vars(cfg))
    # and a new one round-trips unchanged
    again = yaml.load(yaml.dump(cfg), Loader=yaml.Loader)
    assert again.neighbourhood == cfg.neighbourhood and vars(again).keys() == vars(cfg).keys()


def test_study_variants_in_old_and_new_names_reach_the_same_option():
    from stars_gs_ns.benchmark.methods import get_method
    from stars_gs_ns.training.launch import build_config

    new, old = get_method("stars-gs+neighbourhood.lambda_max=0.2"), get_method("stars-gs+nbr_lambda_max=0.2")
    assert dict(new.overrides) == {"pipeline.model.neighbourhood.lambda_max": 0.2}
    for m in (new, old):
        config = build_config("scene", "out", 100, extra=dict(m.overrides))
        assert config.pipeline.model.neighbourhood.lambda_max == 0.2, m.name
