"""A config on disk: its format version, what format 1 means, and what is refused."""

import dataclasses
import json

import pytest

from dadac_jax.config import presets, serialization
from dadac_jax.config.train_config import FORMAT_VERSION
from dadac_jax.core.errors import ConfigError
from dadac_jax.runfiles import checkpoint


def saved(**changes) -> dict:
    d = json.loads(json.dumps(presets.make("fast", env="pendulum").to_dict()))
    d.update(changes)
    return d


def test_a_config_round_trips_with_its_format():
    config = dataclasses.replace(presets.make("fast", env="pendulum", algo="sac_vc"),
                                 obs_delay="gamma", action_delay=(0.5, 0.5),
                                 sensor_delays=("speed=2:3=uniform:1:3",))
    d = json.loads(json.dumps(config.to_dict()))
    assert d["format"] == FORMAT_VERSION == 5
    assert d["sensor_delays"] == ["speed=2:3=uniform:1:3"]
    assert serialization.config_from_dict(d) == dataclasses.replace(
        config, replay_capacity=config.replay_per_env)


def test_format_1_reads_the_fields_it_lacks_as_what_they_meant():
    d = saved()
    del d["format"]
    del d["learner"]["discount_mode"], d["layout"]
    config = serialization.config_from_dict(d)
    assert config.learner.discount_mode == serialization.ADDED_FIELDS["learner.discount_mode"] == "offset"
    assert config.layout == "auto"


def test_format_2_reads_the_fields_added_after_it_as_what_they_meant():
    d = saved(format=2)
    del d["vectorization"]
    assert serialization.ADDED_AFTER_FORMAT_2 == {"vectorization": "sync"}
    assert serialization.config_from_dict(d) == serialization.config_from_dict(saved())
    assert not checkpoint.config_differences(d, saved())


def test_format_3_reads_the_packet_loss_and_control_period_added_after_it_as_none():
    d = saved(format=3)
    del d["obs_loss"], d["action_loss"], d["control_period_ms"]
    assert serialization.ADDED_AFTER_FORMAT_3 == {"obs_loss": 0.0, "action_loss": 0.0,
                                                  "control_period_ms": None}
    assert serialization.config_from_dict(d) == serialization.config_from_dict(saved())
    assert not checkpoint.config_differences(d, saved())
    assert checkpoint.config_differences(d, saved(obs_loss=0.05)) == [("obs_loss", 0.0, 0.05)]


def test_format_4_reads_the_sensor_groups_added_after_it_as_none():
    d = saved(format=4)
    del d["sensor_delays"]
    assert serialization.ADDED_AFTER_FORMAT_4 == {"sensor_delays": ()}
    assert serialization.config_from_dict(d) == serialization.config_from_dict(saved())
    assert not checkpoint.config_differences(d, saved())
    assert checkpoint.config_differences(d, saved(sensor_delays=["a=0:1=fixed:2"])) == [
        ("sensor_delays", [], ["a=0:1=fixed:2"])]


@pytest.mark.parametrize("version", [2, 3, 4, 5])
def test_formats_2_and_on_must_hold_every_field(version):
    d = saved(format=version)
    del d["learner"]["discount_mode"], d["seeds"]
    with pytest.raises(ValueError, match=rf"config \(format {version}\) lacks the fields "
                                         r"\['learner.discount_mode', 'seeds'\]"):
        serialization.config_from_dict(d)


@pytest.mark.parametrize("version", [6, 0, "2", True, None])
def test_an_unknown_format_is_refused_naming_it(version):
    with pytest.raises(ConfigError, match=rf"has format {version!r}, which this version of "
                                          r"dadac-jax does not read \(it reads formats 1 to 5\)"):
        serialization.config_from_dict(saved(format=version))


def test_a_checkpoint_of_an_unknown_format_is_refused_by_the_resume_check():
    current = presets.make("fast", env="pendulum").to_dict()
    with pytest.raises(ConfigError, match="has format 7"):
        checkpoint.check_compatible(saved(format=7), current)
    checkpoint.check_compatible(saved(), current)  # its own format: no difference
