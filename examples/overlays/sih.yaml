# The SITL example's vehicle settings (examples/sitl4_mocap.yaml, where each one's numbers are),
# for a config written for another vehicle:
#   sim-harness sitl --config examples/paper_experiment1.yaml --overlay examples/overlays/sih.yaml --out DIR
# Each section here goes into the config's own; a key here replaces the config's.

vehicle:
  yaw_deg: 90.0           # ENU: facing north, as SIH spawns them
  hover: offboard         # the daemon's own mocap-fed hover after take-off
  hold_kp: 2.5
  hold_ki: 0.3
  hold_kv: 1.0
  velocity_bias_tau: 0.01

control:
  mode: reference
  kp: 1.5
  ki: 0.0
  kv: 1.0
  consensus: measured
  ff: 1.2                 # 1 + MPC_XY_VEL_D_ACC (PX4's default 0.2)
  jerk: 0.15              # the fitted attitude lag, rounded (examples/plants/px4_v1.16_sih.yaml)
  drag: 1.0               # 1/s: SIH's airframe, SIH_KDV / SIH_MASS = 1.0 N/(m/s) / 1 kg
  shift: 0.0125           # s: half a sample

mocap:
  rate_hz: 50
  bridge: {rate_hz: 50}
  velocity_source: estimator
  velocity_fit: quadratic
  velocity_window: 0.15
