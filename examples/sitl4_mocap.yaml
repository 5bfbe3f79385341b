# Four PX4 SITL (SIH) instances flown as a mocap lab flies: `sim-harness sitl`.
# The harness starts the instances, the router, `companion mocap-bridge` (source
# px4-sitl: PX4's ground truth as MOCAP in one shared ENU frame) and the daemons,
# which forward the poses to EKF2 as vision (GNSS off). The paper's G1..G4
# switching topology and delays, on a 1 m circle at 0.5 rad/s.
swarm: sitl4
T: 0.05
axes: 2
gains: {k11: -1.0, k12: -1.5, k21: 0.2, k22: 0.4}   # k11 < 0 anchors the formation's centre

agents:                  # spawn points (ENU, m): a line 1.5 m apart, 2.5 m south of the circle's centre
  - {id: 1, name: uav1, initial: {p: [-2.25, -2.5], v: [0.0, 0.0]}}
  - {id: 2, name: uav2, initial: {p: [-0.75, -2.5], v: [0.0, 0.0]}}
  - {id: 3, name: uav3, initial: {p: [0.75, -2.5], v: [0.0, 0.0]}}
  - {id: 4, name: uav4, initial: {p: [2.25, -2.5], v: [0.0, 0.0]}}

formation:
  type: circle
  radius: 1.0
  omega: 0.5
  assign: auto           # slots by a minimum-cost assignment from where the agents hover: no crossings
  entry: 8.0             # s: the formation starts where they hover, at rest, and is entered along h (no step)

topology:
  graphs:
    G1: {edges: [[2, 1], [3, 2], [4, 3], [1, 4]]}
    G2: {edges: [[1, 2], [2, 3], [3, 4]], undirected: true}
    G3: {edges: [[2, 1], [3, 1], [4, 1]]}
    G4: {edges: [[1, 2], [3, 4]], undirected: true}
  schedule:
    - {graph: G1, duration: 2.5}
    - {graph: G2, duration: 2.5}
    - {graph: G3, duration: 2.5}
    - {graph: G4, duration: 2.5}
  repeat: true

delays:
  tau_max: 3
  symmetric: true
  tau:
    - [1, 2, 1]
    - [2, 3, 1]
    - [1, 3, 2]
    - [3, 4, 2]
    - [1, 4, 3]
    - [2, 4, 3]

safety:
  max_velocity: 1.5
  max_acceleration: 3.0
  geofence: {min: [-5.0, -5.0, 0.0], max: [5.0, 5.0, 3.0]}
  min_separation: 0.3
  # four SIH + four daemons + the bridge on 2 cores starve every loop for 0.2-0.5 s at once (docs/sitl_history.md):
  # 0.2 s ended runs in LoopStalled. A drone's own Pi keeps the default 0.2.
  watchdog_timeout: 0.5

vehicle:
  takeoff_altitude: 1.2
  yaw_deg: 90.0          # ENU: facing north, as SIH spawns them (no turn when OFFBOARD starts)
  hover: offboard        # hover on the daemon's mocap-fed setpoints right after take-off, not in PX4's Hold
  hold_kp: 2.5            # 1.5 wandered 0.04-0.09 m rms in SITL hover; 2.5: 0.026-0.051 (smoothed truth, 2 runs)
  hold_ki: 0.3
  hold_kv: 1.0            # velocity damping on the mocap velocity: SITL hover 0.019-0.033 m rms (0.030-0.052 without)
  velocity_bias_tau: 0.01 # s (the default): PX4's velocity-estimate error, removed within 10 ms; SITL w = 0.5 Df 0.088-0.091 (0.1 s: 0.097-0.104), w = 1 0.099-0.106

control:                 # protocol (5) on an internal reference the vehicle tracks (docs/control.md)
  mode: reference
  kp: 1.5                # SITL w = 0.5: Df 0.151, 0.156 (kp 1.0: 0.160-0.187); kp 2.0 with kv 1.0 no better. ki 0.3 wound up in the entry, ki 0.5 with i_max 0.06: 0.200
  ki: 0.0
  kv: 1.0                # velocity damping on the mocap velocity: SITL w = 0.5 Df 0.106-0.123 (kv 0: 0.147-0.157; 1.5: 0.095-0.111), w = 1 0.135-0.143 (1.5 on a starved host: 0.28-1.06)
  consensus: measured    # (R5): (5)'s neighbour sum against the vehicle's own measured error, so a tracking error all share cancels; SITL (velocity_bias_tau 0.1) w = 0.5 Df 0.095-0.111, mean 0.101 (8 runs; reference: 0.103-0.117, mean 0.110, 7 runs in turn); w = 1 0.123 (0.127)
  ff: 1.2
  jerk: 0.15
  drag: 1.0              # 1/s: SIH's airframe drag, SIH_KDV / SIH_MASS = 1.0 N/(m/s) / 1 kg, paid as feed-forward
  shift: 0.0125          # s: half a sample; the 0.45 s PX4 trailed by without drag feed-forward was the drag

mocap:
  driver: zenoh
  rate_hz: 50
  bridge:                # `companion mocap-bridge`: PX4's ground truth as mocap, in one ENU frame
    source: px4-sitl
    rate_hz: 50          # what the daemons forward to EKF2 (vehicle.mocap_forward_hz); 100 cost the saturated SITL machine ~10 % of a core
    origin: [47.397742, 8.545594, 489.4]   # lat, lon, alt of the frame's origin (SIH's default home)
  velocity_source: estimator # from the poses (the hover then corrects PX4's own velocity estimate)
  velocity_fit: quadratic    # no lag at a constant acceleration; in SITL Df 0.186-0.204 at w = 1 against 0.204-0.229 (slope)
  velocity_window: 0.15      # s

logging: {level: info, record: true, record_dir: records}

sim:                     # what `sim-harness swarm` flies this config on: the plant fitted to SIH, with its drag
  realistic: {attitude_time_constant: 0.28, drag: 0.99}   # examples/plants/px4_v1.16_sih.yaml
