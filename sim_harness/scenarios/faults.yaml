# The fault matrix's swarm (`sim-harness faults`): three agents on a 1.2 m circle
# at 0.5 rad/s, a directed ring, short failsafe timers so each case is over in
# seconds. The sim vehicle's ideal plant: the cases are about the failsafes, not
# the tracking.
swarm: faults
T: 0.05
axes: 2
gains: {k11: -1.0, k12: -1.5, k21: 0.2, k22: 0.4}

agents:
  - {id: 1, name: uav1}
  - {id: 2, name: uav2}
  - {id: 3, name: uav3}

formation: {type: circle, radius: 1.2, omega: 0.5}

topology:
  graph: ring
  graphs:
    ring: {kind: undirected_ring}

delays: {tau_max: 3, default_tau: 1}

safety:
  max_velocity: 1.5
  max_acceleration: 3.0
  geofence: {min: [-5.0, -5.0, -0.5], max: [5.0, 5.0, 3.0]}
  min_separation: 0.3
  mocap_timeout: 0.3
  mocap_land_after: 2.0
  hold_before_land: 3.0
  watchdog_timeout: 0.5   # a loaded 2-core machine running a whole swarm can pause a process for 0.2 s

vehicle: {takeoff_altitude: 0.8, plant: ideal}

logging: {level: info, record: true}
