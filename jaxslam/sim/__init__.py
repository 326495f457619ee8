"""Simulated surface-vessel missions with truth (thesis 4.5.2-4.5.4).

* :mod:`jaxslam.sim.vessel` - Fossen 3-DOF kinetics, lawnmower guidance and control, prescribed
  roll / pitch / heave, RK4.
* :mod:`jaxslam.sim.sensors` - ideal IMU / GNSS of the navigation model, Gauss-Markov biases,
  white noise, antenna lever arms.
* :mod:`jaxslam.sim.mission` - :class:`SimScenario`, :func:`simulate_mission` -> ``MissionLog``.
"""

from jaxslam.sim import mission, sensors, vessel
from jaxslam.sim.mission import (
    ScenarioError,
    SimResult,
    SimScenario,
    load_scenario,
    noise_free,
    scenario_from_dict,
    scenario_to_dict,
    simulate,
    simulate_mission,
)
from jaxslam.sim.sensors import AntennaSpec, GnssSpec, ImuSpec, SidescanSpec
from jaxslam.sim.vessel import ControllerGains, SurveyGeometry, VesselParams, WaveMotion

__all__ = [
    "mission",
    "sensors",
    "vessel",
    "SimScenario",
    "SimResult",
    "ScenarioError",
    "simulate",
    "simulate_mission",
    "noise_free",
    "scenario_from_dict",
    "scenario_to_dict",
    "load_scenario",
    "ImuSpec",
    "AntennaSpec",
    "GnssSpec",
    "SidescanSpec",
    "SurveyGeometry",
    "ControllerGains",
    "VesselParams",
    "WaveMotion",
]
