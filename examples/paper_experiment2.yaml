# The paper's flight experiment 2 (Section 5.3.2): four quadrotors, switching
# topology and the Section 4 delays (50-150 ms), the Section 4 gains and circle, 20 Hz, height held at 1.2 m,
# yaw 0. Delays are measured by the daemon from message timestamps; tau_max
# bounds what is accepted (Remark 4). In simulation the Section 4 delays are injected.
swarm: exp2
T: 0.05
axes: 2
gains: {k11: -5.0, k12: -1.0, k21: 0.2, k22: 0.4}

agents:   # x_i(0) = [p_x, v_x, p_y, v_y] of experiment 2
  - {id: 1, name: uav1, initial: {p: [0.83, -0.50], v: [0.16, 1.00]}}
  - {id: 2, name: uav2, initial: {p: [0.52, 0.73], v: [-0.25, 0.23]}}
  - {id: 3, name: uav3, initial: {p: [-0.96, 0.70], v: [-0.11, -0.77]}}
  - {id: 4, name: uav4, initial: {p: [-0.57, -0.97], v: [0.31, -0.33]}}

formation: {type: circle, radius: 1.0, omega: 3.14, sampling: exact}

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
  symmetric: true     # injected in simulation: 1, 2 or 3 samples = 50, 100, 150 ms
  tau: [[1, 2, 1], [2, 3, 1], [1, 3, 2], [3, 4, 2], [1, 4, 3], [2, 4, 3]]

safety:
  max_velocity: 3.5
  max_acceleration: 10.5
  max_tilt_deg: 50.0    # the circle's 9.86 m/s^2 needs ~45.1 deg of tilt, more than PX4's default 45 deg
                        # (MPC_TILTMAX_AIR): set MPC_TILTMAX_AIR to 50 on the vehicles as well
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

sim: {duration: 40.0, plant: realistic}
