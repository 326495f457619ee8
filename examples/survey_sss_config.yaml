# Configuration for the side-scan example (examples/survey_sss.yaml): defaults everywhere except
# the estimator and the sonar mounting. Every key: README.md, "Configuration".
filter:
  type: eskf
sonar:
  topic: /sonar/sidescan
  lever_arm_frd: [0.3, 0.0, 0.5]
  mounting_rpy_deg: [0.0, 0.0, 0.0]
