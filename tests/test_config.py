"""Run configuration: defaults, TOML round trip, overrides, and errors that name the key."""

from pathlib import Path

import pytest

from deploy.runtime.config import ConfigError, RunConfig, load_config, parse_override

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_the_papers():
    cfg = RunConfig()
    assert (cfg.reward.r_arrive, cfg.reward.r_collision, cfg.reward.c_r) == (150.0, -200.0, 500.0)
    assert cfg.env.n_beams == 10
    assert cfg.learner.replay_capacity == 100_000 and cfg.learner.batch_size == 128
    assert cfg.sac.lr_actor == cfg.sac.lr_critic == 1e-4


def test_shipped_default_file_equals_the_defaults():
    assert load_config(ROOT / "deploy" / "default.toml") == RunConfig()


def test_toml_round_trip(tmp_path):
    cfg = load_config(None, ["actors.count=3", "sac.hidden=[64, 32]", "env.world=env1"])
    p = tmp_path / "run.toml"
    p.write_text(cfg.to_toml())
    assert load_config(p) == cfg
    assert load_config(p).hash() == cfg.hash() != RunConfig().hash()


@pytest.mark.parametrize("text,expected", [
    ("actors.count=4", ("actors", "count", 4)),
    ("env.world=env1", ("env", "world", "env1")),
    ('env.world="eval2"', ("env", "world", "eval2")),
    ("learner.save_replay=false", ("learner", "save_replay", False)),
    ("sac.hidden=[8,8]", ("sac", "hidden", [8, 8])),
])
def test_parse_override(text, expected):
    assert parse_override(text) == expected


@pytest.mark.parametrize("override,fragment", [
    ("actors.count=0", "actors.count"),
    ("actors.cnt=2", "actors.cnt: unknown key"),
    ("nope.x=1", "unknown section [nope]"),
    ("env.obs=lidar", "env.obs"),
    ("env.n_beams=2.5", "expected int"),
    ("learner.save_replay=1", "expected bool"),
    ("robot.v_max=nan", "finite"),
    ("sac.hidden=[64, -1]", "sac.hidden[1]"),
    ("countonly", "section.key=value"),
])
def test_bad_overrides_name_the_key(override, fragment):
    with pytest.raises(ConfigError, match=None) as exc:
        load_config(None, [override])
    assert fragment in str(exc.value)


def test_file_errors_name_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[env]\nworld = 3\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert str(p) in str(exc.value) and "env.world" in str(exc.value)
    p.write_text("[env\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_int_accepted_for_float_and_cross_checks():
    assert load_config(None, ["robot.v_max=1"]).robot.v_max == 1.0
    with pytest.raises(ConfigError, match="range_min_m"):
        load_config(None, ["laser.range_min_m=5.0"])


@pytest.mark.parametrize("old, new", [("env.fov_deg", "laser.fov_deg"),
                                      ("env.camera_width", "camera.width"),
                                      ("env.c_r", "reward.c_r"),
                                      ("env.random_layouts", "randomisation.random_layouts")])
def test_an_old_key_name_names_the_new_one(old, new, tmp_path):
    with pytest.raises(ConfigError, match=f"{old}: renamed to {new}"):
        load_config(None, [f"{old}=1"])
    section, key = old.split(".")
    p = tmp_path / "old.toml"
    p.write_text(f"[{section}]\n{key} = 1\n")
    with pytest.raises(ConfigError, match=f"{p}: {old}: renamed to {new}"):
        load_config(p)


@pytest.mark.parametrize("key", ["env.c_near", "env.bumper_margin_m", "env.narrow_gaps",
                                 "env.camera_clear_min_m"])
def test_a_removed_key_says_it_was_removed(key):
    with pytest.raises(ConfigError, match=f"{key}: not adopted by any shipped policy"):
        load_config(None, [f"{key}=0.1"])
