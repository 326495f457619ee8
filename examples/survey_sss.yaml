# Simulated side-scan survey with a GNSS outage (jaxslam.sim.load_scenario; `jaxslam simulate`).
#
# The example vessel (IMU 200 Hz, two GNSS antennas 5 Hz) runs three 90 m survey lines 20 m apart
# with a side-scan sonar (5 Hz pings, 30 m range) over a 12 m deep textured seabed with standing
# cylinders midway between the lines. GNSS is lost from 140 s to the end (the last line: an AUV
# diving, or a receiver outage), so only the IMU and the sonar's re-observations of targets seen
# before the outage carry the trajectory there. Reprocess with examples/survey_sss_config.yaml:
#
#   jaxslam simulate examples/survey_sss.yaml -o sss.mcap --truth sss_truth.npz
#   jaxslam reprocess sss.mcap -c examples/survey_sss_config.yaml -o sss_out
#
# (loop closures in the smoother, sonar/mosaic.png + landmarks.geojson; tests/test_sonar_reprocess.py)

name: survey_sss
seed: 3
duration_s: 190.0
start_time_ns: 1700000000000000000
origin_lla: [63.44, 10.40, 0.0]
static_s: 30.0

survey:
  leg_length_m: 90.0
  line_spacing_m: 20.0
  n_lines: 4                 # the fourth is not reached in 190 s: targets east of line 3 are seen once
  leg_heading_deg: 0.0

imu:
  initial_accel_bias: [0.02, -0.015, 0.01]
  initial_gyro_bias: [3.0e-4, -2.0e-4, 1.5e-4]

gnss:
  outage_s: [140.0, 1.0e9]   # no fixes from 140 s on

sidescan:
  ping_rate_hz: 5.0
  start_s: 32.0
  topic: /sonar/sidescan
  n_samples: 512
  max_range_m: 30.0
  lever_arm_frd: [0.3, 0.0, 0.5]     # m, transducers in body FRD (must match the config's sonar section)
  mounting_rpy_deg: [0.0, 0.0, 0.0]
  seabed_depth_m: 12.0
  targets_per_gap: 4                 # cylinders between each pair of neighbouring lines
  target_radius_m: 0.5
  target_height_m: 1.0
  seed: 1
