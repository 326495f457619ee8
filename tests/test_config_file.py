"""YAML configuration files: jaxslam.io.config_file (load_config / save_config) and the README table."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import pytest
import yaml

from jaxslam.config import Config, ConfigError, config_from_dict, config_to_dict
from jaxslam.io import config_file
from jaxslam.io.config_file import load_config, save_config

ROOT = Path(__file__).resolve().parents[1]

# A valid value different from the default for every key of the schema (dotted path -> value).
NON_DEFAULT = {
    "topics.imu": "/vessel/imu",
    "topics.gnss_primary": "/vessel/gps_bow/fix",
    "topics.gnss_secondary": "/vessel/gps_stern/fix",
    "imu.accelerometer_noise_density": 1.1e-3,
    "imu.gyroscope_noise_density": 3.3e-4,
    "imu.accelerometer_random_walk": 4.4e-5,
    "imu.gyroscope_random_walk": 5.5e-6,
    "imu.accelerometer_bias_tau_s": 300.0,
    "imu.gyroscope_bias_tau_s": 600.0,
    "imu.initial_accel_bias": [0.01, -0.02, 0.03],
    "imu.initial_gyro_bias": [1e-4, -2e-4, 3e-4],
    "gnss.primary.lever_arm_frd": [1.0, -0.5, -2.0],
    "gnss.primary.sigma_horizontal": 0.02,
    "gnss.primary.sigma_vertical": 0.05,
    "gnss.secondary.lever_arm_frd": [-1.0, 0.5, -2.0],
    "gnss.secondary.sigma_horizontal": 0.025,
    "gnss.secondary.sigma_vertical": 0.06,
    "gnss.mode": "position_heading",
    "gnss.sigma_heading_deg": 0.3,
    "gnss.time_offset_s": 0.012,
    "gnss.use_message_covariance": True,
    "initial.sigma_position_m": 2.5,
    "initial.sigma_velocity_mps": 0.7,
    "initial.sigma_roll_pitch_deg": 3.0,
    "initial.sigma_yaw_deg": 20.0,
    "initial.sigma_accel_bias": 0.1,
    "initial.sigma_gyro_bias": 0.004,
    "initial.alignment_window_s": 2.0,
    "filter.type": "eskf",
    "filter.gating_probability": 0.999,
    "filter.earth_rotation": True,
    "filter.ukf_alpha": [0.01, 0.002, 0.003],
    "filter.ukf_weights": "symmetric",
    "filter.ukf_mean": "iterative",
    "imu.mounting_rpy_deg": [90.0, 0.0, -90.0],
    "imu.initial_accel_bias_sigma": [0.001, 0.001, 0.002],
    "imu.initial_gyro_bias_sigma": [1e-5, 1e-5, 2e-5],
    "imu.orientation_yaw_sigma_deg": 1.5,
    "imu.orientation_yaw_rate_hz": 5.0,
    "imu.orientation_yaw_offset_deg": 2.5,
    "gnss.primary.lever_arm_frd_sigma": [0.005, 0.005, 0.01],
    "gnss.secondary.lever_arm_frd_sigma": [0.006, 0.006, 0.012],
    "gnss.time_offset_s_sigma": 0.002,
    "filter.covariance_interval_s": 0.02,
    "filter.eskf_engine": "slots",
    "filter.ukfm_propagation": "preintegrated",
    "filter.ukfm_engine": "slots",
    "output.rate_hz": 5.0,
    "sonar.topic": "/auv/sidescan",
    "sonar.lever_arm_frd": [0.5, 0.0, 0.3],
    "sonar.mounting_rpy_deg": [0.5, -1.0, 0.2],
    "sonar.blind_zone_m": 1.5,
    "sonar.resolution_m": 0.25,
    "smoother.mode": "fixed_lag",
    "smoother.window_keyframes": 150,
    "smoother.step_keyframes": 50,
    "smoother.max_iterations": 12,
    "smoother.max_keyframe_gap_s": 2.5,
}


def _leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_leaves(v, key + "."))
        else:
            out[key] = v
    return out


def _nest(flat: dict) -> dict:
    out: dict = {}
    for key, v in flat.items():
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return out


def _get(cfg: Config, key: str):
    obj = cfg
    for p in key.split("."):
        obj = getattr(obj, p)
    return obj


def _write(tmp_path: Path, text: str, name: str = "cfg.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ----------------------------------------------------------------------------- schema coverage


def test_non_default_table_covers_schema():
    """The table above names every key of the schema and every value differs from the default."""
    defaults = _leaves(config_to_dict(Config()))
    assert set(NON_DEFAULT) == set(defaults)
    for key, v in NON_DEFAULT.items():
        assert v != defaults[key], key


@pytest.mark.parametrize("key", sorted(NON_DEFAULT))
def test_every_key_round_trips_through_a_file(tmp_path, key):
    """Each key alone in a file (YAML written by PyYAML) loads into its field; the rest default."""
    value = NON_DEFAULT[key]
    data = _nest({key: value})
    p = _write(tmp_path, yaml.safe_dump(data))
    cfg = load_config(p)
    got = _get(cfg, key)
    want = tuple(value) if isinstance(value, list) else value
    assert got == want
    assert type(got) is type(want)
    # everything else keeps its default
    others = {k: v for k, v in _leaves(config_to_dict(cfg)).items() if k != key}
    defaults = _leaves(config_to_dict(Config()))
    for k, v in others.items():
        if key.startswith("gnss.primary.") and k.startswith("gnss.primary."):
            continue  # a partial antenna section takes AntennaConfig's own defaults
        if key.startswith("gnss.secondary.") and k.startswith("gnss.secondary."):
            continue
        assert v == defaults[k], k


def test_all_keys_at_once_and_save_load(tmp_path):
    p = _write(tmp_path, yaml.safe_dump(_nest(NON_DEFAULT)))
    cfg = load_config(p)
    for key, value in NON_DEFAULT.items():
        want = tuple(value) if isinstance(value, list) else value
        assert _get(cfg, key) == want, key
    out = tmp_path / "saved.yaml"
    save_config(cfg, out)
    assert load_config(out) == cfg
    # the saved file names every key, explicitly
    saved = yaml.safe_load(out.read_text())
    assert set(_leaves(saved)) == set(NON_DEFAULT)


@pytest.mark.parametrize(
    "cfg",
    [
        Config(),
        config_from_dict({"gnss": {"secondary": None}, "topics": {"gnss_secondary": None}}),
        config_from_dict(
            {"imu": {"accelerometer_bias_tau_s": 123.456789012345678, "gyroscope_noise_density": 1e-7}}
        ),
    ],
    ids=["defaults", "single-antenna", "awkward-floats"],
)
def test_save_config_loads_back_equal(tmp_path, cfg):
    p = tmp_path / "c.yaml"
    save_config(cfg, p)
    assert load_config(p) == cfg
    assert [f.name for f in tmp_path.iterdir()] == ["c.yaml"]  # no temporary left behind


def test_save_config_keeps_inf_and_none(tmp_path):
    p = tmp_path / "c.yaml"
    save_config(config_from_dict({"gnss": {"secondary": None}}), p)
    text = p.read_text()
    assert "secondary: null" in text
    assert "accelerometer_bias_tau_s: .inf" in text
    cfg = load_config(p)
    assert cfg.gnss.secondary is None
    assert math.isinf(cfg.imu.accelerometer_bias_tau_s)


def test_save_config_is_atomic(tmp_path, monkeypatch):
    """A crash while writing leaves the previous file as it was and no temporary file."""
    p = tmp_path / "c.yaml"
    save_config(Config(), p)
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        save_config(config_from_dict({"output": {"rate_hz": 1.0}}), p)
    assert p.read_bytes() == before
    assert [f.name for f in tmp_path.iterdir()] == ["c.yaml"]


# ----------------------------------------------------------------------------- parsing details


def test_example_mission_config_has_the_issue_keys():
    cfg = load_config(ROOT / "examples" / "mission.yaml")
    assert cfg.topics.imu == "/imu/data"
    assert cfg.topics.gnss_primary == "/gnss/primary/fix"
    assert cfg.topics.gnss_secondary == "/gnss/secondary/fix"
    assert cfg.imu.accelerometer_noise_density == 6.0e-4
    assert cfg.imu.gyroscope_noise_density == 1.2e-4
    assert cfg.imu.accelerometer_random_walk == 2.0e-5
    assert cfg.imu.gyroscope_random_walk == 2.0e-6
    assert cfg.gnss.primary.lever_arm_frd == (0.45, -0.35, -0.60)
    assert cfg.gnss.secondary.lever_arm_frd == (0.45, 0.35, -0.60)
    for a in (cfg.gnss.primary, cfg.gnss.secondary):
        assert (a.sigma_horizontal, a.sigma_vertical) == (0.015, 0.03)


def test_empty_file_is_the_default(tmp_path):
    assert load_config(_write(tmp_path, "")) == Config()
    assert load_config(_write(tmp_path, "# only a comment\n")) == Config()


def test_yaml12_floats(tmp_path):
    """1e-3 without a dot is a number (PyYAML's YAML 1.1 would make it a string)."""
    p = _write(tmp_path, "imu:\n  gyroscope_noise_density: 1e-4\n  accelerometer_noise_density: 5E-4\n")
    cfg = load_config(p)
    assert cfg.imu.gyroscope_noise_density == 1e-4
    assert cfg.imu.accelerometer_noise_density == 5e-4
    p = _write(tmp_path, "gnss:\n  sigma_heading_deg: 2e-1\n")
    assert load_config(p).gnss.sigma_heading_deg == 0.2


def test_single_antenna(tmp_path):
    cfg = load_config(_write(tmp_path, "gnss:\n  secondary: null\n"))
    assert cfg.gnss.secondary is None
    assert cfg.gnss.primary == Config().gnss.primary


def _error(tmp_path, text) -> str:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(str(p)), msg
    return msg


@pytest.mark.parametrize(
    "text, words",
    [
        ("colour: blue\n", ["colour"]),
        ("imu:\n  gyro_noise: 1.0e-4\n", ["gyro_noise", "imu"]),
        ("gnss:\n  primary:\n    lever_arm: [0, 0, 0]\n", ["lever_arm", "gnss.primary"]),
        ("filter:\n  type: ukfm\n  gate: 0.99\n", ["gate", "filter"]),
    ],
)
def test_unknown_key_names_key_and_file(tmp_path, text, words):
    msg = _error(tmp_path, text)
    for w in words:
        assert w in msg


@pytest.mark.parametrize(
    "text, key",
    [
        ("imu:\n  accelerometer_noise_density: abc\n", "imu.accelerometer_noise_density"),
        ("imu:\n  accelerometer_noise_density: true\n", "imu.accelerometer_noise_density"),
        ("imu:\n  gyroscope_random_walk: -1.0e-6\n", "imu.gyroscope_random_walk"),
        ("gnss:\n  primary:\n    lever_arm_frd: [0.4, 0.3]\n", "gnss.primary.lever_arm_frd"),
        ("gnss:\n  primary:\n    lever_arm_frd: [a, b, c]\n", "gnss.primary.lever_arm_frd"),
        ("gnss:\n  primary:\n    lever_arm_frd: 0.5\n", "gnss.primary.lever_arm_frd"),
        ("gnss:\n  secondary:\n    sigma_vertical: 0\n", "gnss.secondary.sigma_vertical"),
        ("gnss:\n  mode: heading\n", "gnss.mode"),
        ("gnss:\n  use_message_covariance: maybe\n", "gnss.use_message_covariance"),
        ("topics:\n  imu: 5\n", "topics.imu"),
        ("filter:\n  type: kalman\n", "filter.type"),
        ("filter:\n  gating_probability: 1.5\n", "filter.gating_probability"),
        ("filter:\n  earth_rotation: 1\n", "filter.earth_rotation"),
        ("output:\n  rate_hz: .nan\n", "output.rate_hz"),
        ("imu: [1, 2]\n", "imu"),
        ("smoother:\n  mode: incremental\n", "smoother.mode"),
        ("smoother:\n  window_keyframes: 20.5\n", "smoother.window_keyframes"),
        ("smoother:\n  step_keyframes: true\n", "smoother.step_keyframes"),
        ("smoother:\n  window_keyframes: 50\n  step_keyframes: 50\n", "step_keyframes < window_keyframes"),
        ("smoother:\n  max_iterations: 0\n", "smoother.max_iterations"),
        ("smoother:\n  max_keyframe_gap_s: 0\n", "smoother.max_keyframe_gap_s"),
        ("imu:\n  orientation_yaw_sigma_deg: -1\n", "imu.orientation_yaw_sigma_deg"),
        ("imu:\n  orientation_yaw_rate_hz: 0\n", "imu.orientation_yaw_rate_hz"),
        ("filter:\n  eskf_engine: fast\n", "filter.eskf_engine"),
        ("filter:\n  ukfm_engine: fast\n", "filter.ukfm_engine"),
        (
            "gnss:\n  mode: position_heading\n  primary:\n    lever_arm_frd: [0, 0, 0]\n"
            "  secondary:\n    lever_arm_frd: [0, 0, 0]\n",
            "antenna baseline",
        ),
    ],
)
def test_wrong_types_and_values_name_key_and_file(tmp_path, text, key):
    msg = _error(tmp_path, text)
    assert key in msg


def test_top_level_not_a_mapping(tmp_path):
    msg = _error(tmp_path, "- imu\n- gnss\n")
    assert "mapping" in msg


def test_duplicate_key_is_an_error(tmp_path):
    msg = _error(tmp_path, "imu:\n  gyroscope_noise_density: 1.0e-4\n  gyroscope_noise_density: 2.0e-4\n")
    assert "duplicate key 'gyroscope_noise_density'" in msg
    assert f"{tmp_path / 'cfg.yaml'}:3:" in msg  # file:line:column


def test_invalid_yaml_names_file_and_line(tmp_path):
    msg = _error(tmp_path, "imu:\n  gyroscope_noise_density: [1.0e-4\noutput: {}\n")
    assert re.search(r"cfg\.yaml:\d+:\d+: invalid YAML", msg), msg


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: configuration file not found"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    p = tmp_path / "bin.yaml"
    p.write_bytes(b"\xff\xfe\x00imu")
    with pytest.raises(ConfigError, match="bin.yaml: not a text"):
        load_config(p)


def test_unsafe_tags_are_rejected(tmp_path):
    """safe_load semantics: no Python object construction from a configuration file."""
    _error(tmp_path, "imu: !!python/object/apply:os.system ['true']\n")


# ----------------------------------------------------------------------------- README table


def _readme_table() -> dict[str, str]:
    """Rows ``| `key` | unit | `default` | meaning |`` of README.md's configuration tables."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    rows = {}
    for m in re.finditer(r"^\|\s*`([a-z_]+(?:\.[a-z_]+)+)`\s*\|([^|]*)\|\s*`([^`]*)`\s*\|", text, re.M):
        rows[m.group(1)] = m.group(3)
    return rows


def test_readme_documents_every_key_with_its_default():
    rows = _readme_table()
    defaults = _leaves(config_to_dict(Config()))
    assert set(rows) == set(defaults), (
        f"missing in README: {sorted(set(defaults) - set(rows))}; "
        f"not in the schema: {sorted(set(rows) - set(defaults))}"
    )
    for key, text in rows.items():
        documented = config_file.read_yaml_text(f"v: {text}")["v"]
        want = defaults[key]
        if isinstance(want, float) and isinstance(documented, (int, float)):
            assert math.isclose(float(documented), want, rel_tol=0, abs_tol=0) or (
                math.isinf(want) and math.isinf(documented)
            ), key
        else:
            assert documented == want, key


# ----------------------------------------------------------------------------- formerly known gaps
# Behaviour fixed in jaxslam/config.py (these were strict xfails until the fix).


def test_empty_section_is_defaults_or_a_config_error(tmp_path):
    p = _write(tmp_path, "imu:\n")
    try:
        cfg = load_config(p)
    except ConfigError:
        return
    assert cfg.imu == Config().imu


def test_sigma_heading_must_be_a_number(tmp_path):
    _error(tmp_path, "gnss:\n  sigma_heading_deg: abc\n")


def test_partial_antenna_section_keeps_the_documented_defaults(tmp_path):
    cfg = load_config(_write(tmp_path, "gnss:\n  primary: {sigma_horizontal: 0.02}\n"))
    assert cfg.gnss.primary.lever_arm_frd == Config().gnss.primary.lever_arm_frd


def test_required_topic_cannot_be_null(tmp_path):
    _error(tmp_path, "topics:\n  imu: null\n")
