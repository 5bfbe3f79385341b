# The paper's flight experiment 2 (Section 5.3.2): four quadrotors, switching
# topology and the Section 4 delays (1-3 samples = 50-150 ms among the UAVs),
# the Section 4 gains, 20 Hz, height held at 1.2 m, yaw 0. delays.inject makes
# the daemons use x_j(k - tau_ij) with the tau_ij below on top of the link (as
# the experiment did); tau_max bounds what is accepted (Remark 4).
#
# What reproduces the paper's flights best (sim-harness paper-flights, README
# "The paper's flights"):
# - omega 0.5 rad/s, not the 3.14 the text states. The paper reports UAV 1's
#   velocity swinging with amplitude 0.5 m/s: on a 1 m circle that is w r at
#   w = 0.5. The 3.14 rad/s circle needs 3.14 m/s and 9.9 m/s^2 (45 deg of
#   tilt) in a mocap room; flown so in sim-harness swarm, the agents close to
#   within 0.15-0.3 m (separation failsafe) in either control mode, and in the
#   simulator Df stays at 1.5 (reference mode) or diverges (direct).
# - control.mode reference: the paper's k11 = -5 is unstable on the lagged
#   vehicle in direct mode (Df 3-8 at w = 0.5 in the simulator,
#   docs/control.md); reference mode runs protocol (5) with these gains on an
#   internal double integrator the vehicle tracks.
# The swarm harness starts each agent hovering at the paper's initial position
# (a hovering vehicle cannot be given its initial velocity).
swarm: exp2
T: 0.05
axes: 2
gains: {k11: -5.0, k12: -1.0, k21: 0.2, k22: 0.4}

agents:   # x_i(0) = [p_x, v_x, p_y, v_y] of experiment 2
  - {id: 1, name: uav1, initial: {p: [0.83, -0.50], v: [0.16, 1.00]}}
  - {id: 2, name: uav2, initial: {p: [0.52, 0.73], v: [-0.25, 0.23]}}
  - {id: 3, name: uav3, initial: {p: [-0.96, 0.70], v: [-0.11, -0.77]}}
  - {id: 4, name: uav4, initial: {p: [-0.57, -0.97], v: [0.31, -0.33]}}

# The text gives r = 1 m, w = 3.14 rad/s (see above) and "a phase difference of pi/2 among the UAVs", not
# the phases themselves: its initial positions sit on the circle pi/2 apart, starting at -33 deg (each within
# 12 deg), so phi_i = -33 deg + (i - 1) 90 deg; with the Section 4 phases (i - 1) pi/2 the agents would start
# up to 1.7 m from their slots.
formation:
  type: circle
  radius: 1.0
  omega: 0.5
  phases: [-0.58, 0.99, 2.56, 4.13]
  sampling: exact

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

delays:
  tau_max: 3          # 150 ms at T = 0.05 s
  inject: true        # the daemons add these delays (the simulator applies them anyway)
  symmetric: true     # 1, 2 or 3 samples = 50, 100, 150 ms
  tau: [[1, 2, 1], [2, 3, 1], [1, 3, 2], [3, 4, 2], [1, 4, 3], [2, 4, 3]]

safety:
  max_velocity: 3.5     # the 0.5 rad/s circle needs 0.5 m/s and 0.25 m/s^2 (tilt 1.5 deg); the text's 3.14 rad/s
                        # circle would need max_acceleration 10.5 and max_tilt_deg 50 (MPC_TILTMAX_AIR 50)
  geofence: {min: [-2.5, -2.5, 0.0], max: [2.5, 2.5, 2.5]}

transport:
  mode: peer
  listen: ["tcp/0.0.0.0:7447"]
  connect: ["tcp/192.168.1.100:7447"]   # the ground station's router

vehicle:
  driver: mavsdk
  connection: "serial:///dev/serial0:921600"   # the Pi's UART to the flight controller
  instance_ports: false
  takeoff_altitude: 1.2
  setpoint_mode: velocity_acceleration

mocap: {driver: zenoh, frame: optitrack_yup, rate_hz: 20}

control:
  mode: reference     # the paper's k11 = -5 on the lagged vehicle (direct diverges); companion check --plant
                      # realistic passes it (margin 0.0107); docs/control.md

sim: {duration: 40.0, plant: realistic}
