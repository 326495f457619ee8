"""Mission configuration: typed, validated, with documented defaults.

The schema is the one the CLI reads from YAML (``jaxslam.io.config_file``) and ``tune`` /
``calibrate`` write back. IMU noise names and units follow Kalibr. Unknown keys are an error that
names them. ``None`` for ``gnss.secondary`` means a single-antenna setup.

Every field is documented in README.md ("Configuration").
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Optional

__all__ = [
    "ConfigError",
    "Topics",
    "ImuConfig",
    "AntennaConfig",
    "GnssConfig",
    "InitialConfig",
    "FilterConfig",
    "OutputConfig",
    "SonarConfig",
    "SmootherConfig",
    "Config",
    "config_from_dict",
    "config_to_dict",
]


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message names the key path."""


@dataclasses.dataclass(frozen=True)
class Topics:
    imu: str = "/imu/data"
    gnss_primary: str = "/gnss/primary/fix"
    gnss_secondary: Optional[str] = "/gnss/secondary/fix"


@dataclasses.dataclass(frozen=True)
class ImuConfig:
    """IMU noise model (continuous-time densities, Kalibr names and units)."""

    accelerometer_noise_density: float = 6.0e-4  # m/s^2/sqrt(Hz)
    gyroscope_noise_density: float = 1.2e-4  # rad/s/sqrt(Hz)
    accelerometer_random_walk: float = 2.0e-5  # m/s^3/sqrt(Hz)
    gyroscope_random_walk: float = 2.0e-6  # rad/s^2/sqrt(Hz)
    # first-order Gauss-Markov correlation times (s); inf = random walk (thesis eq. 4 limit)
    accelerometer_bias_tau_s: float = math.inf
    gyroscope_bias_tau_s: float = math.inf
    initial_accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s^2, FRD
    initial_gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad/s, FRD
    # rotation of the IMU's sensor frame (after the FLU -> FRD conversion) into body FRD, as ZYX
    # roll/pitch/yaw (deg): samples are rotated by R_body_imu before filtering
    mounting_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # 1-sigma of the initial biases as fitted by `jaxslam calibrate` (informational)
    initial_accel_bias_sigma: Optional[tuple[float, float, float]] = None
    initial_gyro_bias_sigma: Optional[tuple[float, float, float]] = None
    # AHRS aiding: the yaw of the IMU message's orientation (an AHRS / magnetometer heading) as a
    # measurement, 1-sigma in deg (None: not used), at most this rate (Hz), after subtracting the
    # offset (deg: AHRS yaw minus true yaw, e.g. magnetic declination or the AHRS's own zero)
    orientation_yaw_sigma_deg: Optional[float] = None
    orientation_yaw_rate_hz: float = 10.0
    orientation_yaw_offset_deg: float = 0.0


@dataclasses.dataclass(frozen=True)
class AntennaConfig:
    lever_arm_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, body FRD
    sigma_horizontal: float = 0.015  # m (1-sigma, north and east each)
    sigma_vertical: float = 0.03  # m (1-sigma, down)
    lever_arm_frd_sigma: Optional[tuple[float, float, float]] = None  # from `calibrate` (m)


@dataclasses.dataclass(frozen=True)
class GnssConfig:
    primary: AntennaConfig = AntennaConfig(lever_arm_frd=(0.45, -0.35, -0.60))
    secondary: Optional[AntennaConfig] = AntennaConfig(lever_arm_frd=(0.45, 0.35, -0.60))
    # "positions": each antenna's position through its lever arm (sequential 3-D updates);
    # "position_heading": primary position + baseline heading (thesis eq. 6).
    mode: str = "positions"
    sigma_heading_deg: Optional[float] = None  # default: derived from sigmas and baseline length
    time_offset_s: float = 0.0  # fix stamp minus true measurement time (s)
    time_offset_s_sigma: Optional[float] = None  # from `calibrate` (s)
    use_message_covariance: bool = False  # file sigmas win; True: use valid message covariances


@dataclasses.dataclass(frozen=True)
class InitialConfig:
    """Initial uncertainty (1-sigma) after alignment."""

    sigma_position_m: float = 1.0
    sigma_velocity_mps: float = 0.5
    sigma_roll_pitch_deg: float = 2.0
    sigma_yaw_deg: float = 10.0
    sigma_accel_bias: float = 0.05  # m/s^2
    sigma_gyro_bias: float = 0.002  # rad/s
    alignment_window_s: float = 1.0  # accelerometer averaging window for roll/pitch


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    type: str = "ukfm"  # "ukfm" or "eskf"
    gating_probability: float = 0.9999  # chi-square gate; 1.0 disables gating
    earth_rotation: bool = False
    ukf_alpha: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)  # state, noise, update spreads
    ukf_weights: str = "unscented"  # "unscented" (Brossard et al.) or "symmetric" (thesis 5.6.7)
    ukf_mean: str = "ukfm"  # "ukfm" (propagated centre) or "iterative" (manifold mean, 5.6.6)
    # ESKF: propagate the covariance every this many seconds (error dynamics averaged in
    # between, Groves 14.2.5); 0 = at every IMU step
    covariance_interval_s: float = 0.05
    # ESKF driver: "epochs" (one scan step per GNSS epoch, jaxslam.filters.nav_epochs; needs
    # covariance_interval_s > 0) or "slots" (one per IMU sample, jaxslam.filters.nav); same result
    eskf_engine: str = "epochs"
    # UKF-M propagation: "steps" (sigma points through every IMU step), "preintegrated" (the
    # mean at every step, the sigma points once per covariance_interval_s and before every
    # update, through the IMU preintegration; jaxslam.filters.nav_ukfm.PreintPending) or
    # "auto": "preintegrated" when covariance_interval_s > 0 and ukf_mean is "ukfm" (the
    # ESKF's convention: interval 0 = at every step), else "steps" (resolved_ukfm_propagation)
    ukfm_propagation: str = "auto"
    # preintegrated UKF-M driver: "epochs" (one scan step per GNSS epoch, the epoch's
    # preintegration parallel in time; jaxslam.filters.nav_epochs) or "slots" (one per IMU
    # sample); same result
    ukfm_engine: str = "epochs"


def resolved_ukfm_propagation(f: "FilterConfig") -> str:
    """``f.ukfm_propagation`` with "auto" resolved: "preintegrated" when the covariance is
    deferred (``covariance_interval_s > 0``) and the mean is the propagated centre
    (``ukf_mean: ukfm``, which the preintegrated propagation needs), else "steps"."""
    if f.ukfm_propagation != "auto":
        return f.ukfm_propagation
    return "preintegrated" if f.covariance_interval_s > 0.0 and f.ukf_mean == "ukfm" else "steps"


@dataclasses.dataclass(frozen=True)
class OutputConfig:
    rate_hz: float = 10.0


@dataclasses.dataclass(frozen=True)
class SonarConfig:
    """Side-scan sonar (``jaxslam mosaic``): MCAP topic of the pings, transducer mounting in body
    FRD (:class:`jaxslam.sonar.types.SonarMounting`), blind zone and local-map / mosaic grid."""

    topic: str = "/sonar/sidescan"  # MCAP topic (jaxslam.sonar.io_mcap.DEFAULT_TOPIC)
    lever_arm_frd: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, acoustic centre in body FRD
    mounting_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ZYX roll/pitch/yaw of the sonar frame
    blind_zone_m: float = 0.0  # slant range (m) below which samples are discarded
    resolution_m: float = 0.1  # ground-range cell and map pixel size (m)


@dataclasses.dataclass(frozen=True)
class SmootherConfig:
    """The mission smoother of ``reprocess`` (``jaxslam.smoother.mission``): ``mode`` "batch"
    (the whole mission in one factor graph) or "fixed_lag" (bounded memory: windows of
    ``window_keyframes`` keyframes, ``step_keyframes`` of them reported and marginalised per
    window; keyframes are at the GNSS fix stamps)."""

    mode: str = "batch"
    window_keyframes: int = 200
    step_keyframes: int = 100
    max_iterations: int = 30  # Levenberg-Marquardt iterations per solve
    # GNSS gaps (and a tail after the last fix) longer than this (s) get keyframes about one
    # fix interval apart, so the smoothed trajectory covers them
    max_keyframe_gap_s: float = 1.0


@dataclasses.dataclass(frozen=True)
class Config:
    topics: Topics = Topics()
    imu: ImuConfig = ImuConfig()
    gnss: GnssConfig = GnssConfig()
    initial: InitialConfig = InitialConfig()
    filter: FilterConfig = FilterConfig()
    output: OutputConfig = OutputConfig()
    sonar: SonarConfig = SonarConfig()
    smoother: SmootherConfig = SmootherConfig()


_NESTED = {
    Config: ("topics", "imu", "gnss", "initial", "filter", "output", "sonar", "smoother"),
    GnssConfig: ("primary", "secondary"),
}
_NULLABLE_SECTIONS = {"gnss.secondary"}


def _build(base, data: Any, path: str):
    """A copy of the dataclass instance ``base`` with the keys of ``data`` replaced (nested
    sections built on the default instance, so a partial section keeps the other defaults)."""
    cls = type(base)
    if data is None:
        return base
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'configuration'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        where = f" in {path}" if path else ""
        raise ConfigError(f"unknown configuration key(s){where}: {', '.join(unknown)}")
    changes = {}
    for name, value in data.items():
        key = f"{path}.{name}" if path else name
        if name in _NESTED.get(cls, ()):
            default = getattr(base, name)
            if default is None:  # gnss.secondary disabled in the base: use a fresh antenna
                default = AntennaConfig(lever_arm_frd=(0.45, 0.35, -0.60))
            if value is None:
                changes[name] = None if key in _NULLABLE_SECTIONS else default
            else:
                changes[name] = _build(default, value, key)
            continue
        changes[name] = _coerce(value, hints[name], key)
    return dataclasses.replace(base, **changes)


def _coerce(value: Any, hint: Any, key: str):
    """Check and convert ``value`` to the annotated type ``hint``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        if value is None:
            return None
        hint = next(a for a in args if a is not type(None))
    elif value is None:
        raise ConfigError(f"{key}: must be given (null is not allowed)")
    if typing.get_origin(hint) is tuple:
        n = len(typing.get_args(hint))
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise ConfigError(f"{key}: expected a list of {n} numbers, got {value!r}")
        return tuple(_number(v, key) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is float:
        return _number(value, key)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"{key}: unsupported annotation {hint!r}")  # pragma: no cover


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a number, got {value!r}") from None
    if math.isnan(v):
        raise ConfigError(f"{key}: value is NaN")
    return v


def _validate(cfg: Config) -> Config:
    positive = {
        "imu.accelerometer_noise_density": cfg.imu.accelerometer_noise_density,
        "imu.gyroscope_noise_density": cfg.imu.gyroscope_noise_density,
        "imu.accelerometer_random_walk": cfg.imu.accelerometer_random_walk,
        "imu.gyroscope_random_walk": cfg.imu.gyroscope_random_walk,
        "imu.accelerometer_bias_tau_s": cfg.imu.accelerometer_bias_tau_s,
        "imu.gyroscope_bias_tau_s": cfg.imu.gyroscope_bias_tau_s,
        "gnss.primary.sigma_horizontal": cfg.gnss.primary.sigma_horizontal,
        "gnss.primary.sigma_vertical": cfg.gnss.primary.sigma_vertical,
        "output.rate_hz": cfg.output.rate_hz,
        "sonar.resolution_m": cfg.sonar.resolution_m,
        "initial.sigma_position_m": cfg.initial.sigma_position_m,
        "initial.sigma_velocity_mps": cfg.initial.sigma_velocity_mps,
        "initial.sigma_roll_pitch_deg": cfg.initial.sigma_roll_pitch_deg,
        "initial.sigma_yaw_deg": cfg.initial.sigma_yaw_deg,
        "initial.sigma_accel_bias": cfg.initial.sigma_accel_bias,
        "initial.sigma_gyro_bias": cfg.initial.sigma_gyro_bias,
        "initial.alignment_window_s": cfg.initial.alignment_window_s,
        "imu.orientation_yaw_rate_hz": cfg.imu.orientation_yaw_rate_hz,
    }
    if cfg.imu.orientation_yaw_sigma_deg is not None:
        positive["imu.orientation_yaw_sigma_deg"] = cfg.imu.orientation_yaw_sigma_deg
    if not math.isfinite(cfg.imu.orientation_yaw_offset_deg):
        raise ConfigError(f"imu.orientation_yaw_offset_deg: must be finite, got {cfg.imu.orientation_yaw_offset_deg}")
    if cfg.gnss.secondary is not None:
        positive["gnss.secondary.sigma_horizontal"] = cfg.gnss.secondary.sigma_horizontal
        positive["gnss.secondary.sigma_vertical"] = cfg.gnss.secondary.sigma_vertical
    for key, v in positive.items():
        if not v > 0.0:
            raise ConfigError(f"{key}: must be > 0, got {v!r}")
    if not cfg.sonar.blind_zone_m >= 0.0 or not all(math.isfinite(v) for v in cfg.sonar.lever_arm_frd + cfg.sonar.mounting_rpy_deg):
        raise ConfigError("sonar: blind_zone_m must be >= 0 and the mounting finite")
    sm = cfg.smoother
    if sm.mode not in ("batch", "fixed_lag"):
        raise ConfigError(f"smoother.mode: must be 'batch' or 'fixed_lag', got {sm.mode!r}")
    if not 1 <= sm.step_keyframes < sm.window_keyframes:
        raise ConfigError(
            "smoother: needs 1 <= step_keyframes < window_keyframes, got "
            f"step_keyframes={sm.step_keyframes}, window_keyframes={sm.window_keyframes}"
        )
    if sm.max_iterations < 1:
        raise ConfigError(f"smoother.max_iterations: must be >= 1, got {sm.max_iterations}")
    if not (math.isfinite(sm.max_keyframe_gap_s) and sm.max_keyframe_gap_s > 0.0):
        raise ConfigError(f"smoother.max_keyframe_gap_s: must be finite and > 0, got {sm.max_keyframe_gap_s}")
    if cfg.filter.type not in ("ukfm", "eskf"):
        raise ConfigError(f"filter.type: must be 'ukfm' or 'eskf', got {cfg.filter.type!r}")
    if cfg.filter.ukfm_engine not in ("epochs", "slots"):
        raise ConfigError(f"filter.ukfm_engine: must be 'epochs' or 'slots', got {cfg.filter.ukfm_engine!r}")
    if cfg.filter.eskf_engine not in ("epochs", "slots"):
        raise ConfigError(f"filter.eskf_engine: must be 'epochs' or 'slots', got {cfg.filter.eskf_engine!r}")
    if cfg.filter.ukf_weights not in ("unscented", "symmetric"):
        raise ConfigError(
            f"filter.ukf_weights: must be 'unscented' or 'symmetric', got {cfg.filter.ukf_weights!r}"
        )
    if cfg.filter.ukf_mean not in ("ukfm", "iterative"):
        raise ConfigError(f"filter.ukf_mean: must be 'ukfm' or 'iterative', got {cfg.filter.ukf_mean!r}")
    if cfg.filter.ukfm_propagation not in ("auto", "steps", "preintegrated"):
        raise ConfigError(
            "filter.ukfm_propagation: must be 'auto', 'steps' or 'preintegrated', "
            f"got {cfg.filter.ukfm_propagation!r}"
        )
    if cfg.gnss.mode not in ("positions", "position_heading"):
        raise ConfigError(
            f"gnss.mode: must be 'positions' or 'position_heading', got {cfg.gnss.mode!r}"
        )
    if cfg.gnss.mode == "position_heading" and cfg.gnss.secondary is None:
        raise ConfigError("gnss.mode: 'position_heading' needs gnss.secondary")
    if cfg.gnss.mode == "position_heading":
        # the heading's sigma is derived from the baseline (sigma_pos sqrt(2) / |b|): a zero
        # baseline would give an infinite sigma, i.e. a heading measurement that does nothing
        b = math.dist(cfg.gnss.secondary.lever_arm_frd, cfg.gnss.primary.lever_arm_frd)
        if not b >= 0.01:
            raise ConfigError(
                f"gnss.mode: 'position_heading' needs an antenna baseline (secondary minus primary "
                f"lever_arm_frd) of at least 0.01 m, got {b:.4g} m; use mode 'positions' (e.g. to "
                "calibrate lever arms from zero)"
            )
    topics = [cfg.topics.imu, cfg.topics.gnss_primary]
    if cfg.gnss.secondary is not None and cfg.topics.gnss_secondary is not None:
        topics.append(cfg.topics.gnss_secondary)
    if len(set(topics)) != len(topics):
        raise ConfigError(f"topics: the IMU and GNSS topics must differ, got {topics}")
    if not 0.0 < cfg.filter.gating_probability <= 1.0:
        raise ConfigError(
            f"filter.gating_probability: must be in (0, 1], got {cfg.filter.gating_probability!r}"
        )
    return cfg


def config_from_dict(data: Optional[dict]) -> Config:
    """Build and validate a :class:`Config` from a plain mapping (parsed YAML).

    Missing keys take their defaults; ``gnss: {secondary: null}`` selects a single antenna."""
    return _validate(_build(Config(), data or {}, ""))


def config_to_dict(cfg: Config) -> dict:
    """Plain mapping (lists instead of tuples), the inverse of :func:`config_from_dict`."""

    def conv(obj):
        if dataclasses.is_dataclass(obj):
            return {f.name: conv(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, tuple):
            return [conv(v) for v in obj]
        return obj

    return conv(cfg)
