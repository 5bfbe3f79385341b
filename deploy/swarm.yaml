# A lab deployment: four drones, a ground station at 192.168.1.100 running
# the zenoh router (systemd/companion-router.service) and the mocap bridge
# that publishes MOCAP poses on lab4/mocap/<id>. Start from this file and
# `companion config check` it before copying it to the drones.
swarm: lab4
T: 0.05
axes: 2
gains: {k11: 0.0, k12: -1.0, k21: 0.2, k22: 0.4}   # Theorem 1 holds; see `companion check`
agents:
  - {id: 1, name: uav1}
  - {id: 2, name: uav2}
  - {id: 3, name: uav3}
  - {id: 4, name: uav4}
formation: {type: circle, radius: 1.0, omega: 0.5}   # start slow: the paper's 3.14 rad/s asks ~1 g
topology:
  graphs:
    ring: {kind: undirected_ring}
  graph: ring
delays: {tau_max: 3}
safety:
  max_velocity: 1.5
  max_acceleration: 3.0
  geofence: {min: [-2.5, -2.5, 0.0], max: [2.5, 2.5, 2.2]}
  min_separation: 0.5
transport:
  mode: client
  connect: ["tcp/192.168.1.100:7447"]
vehicle:
  driver: mavsdk
  connection: "serial:///dev/serial0:921600"
  instance_ports: false
  takeoff_altitude: 1.2
mocap: {driver: zenoh, frame: enu, rate_hz: 100}
logging: {level: info, record: true, record_dir: records}
