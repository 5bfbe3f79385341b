# A formation change in flight: six agents hold a hexagon, blend into a line
# at t = 15 s and into a wedge at t = 30 s (C2 transitions of 4 s), with the
# paper's gain structure and a fixed undirected ring.
swarm: change6
T: 0.05
axes: 2
gains: {k11: -1.0, k12: -1.5, k21: 0.2, k22: 0.4}

agents: [{id: 1}, {id: 2}, {id: 3}, {id: 4}, {id: 5}, {id: 6}]

formation:
  type: sequence
  transition: 4.0
  steps:
    - {start: 0.0, shape: {type: polygon, radius: 1.5}}
    - {start: 15.0, shape: {type: line, spacing: 0.8, heading_deg: 0}}
    - {start: 30.0, shape: {type: wedge, spacing: 0.8, angle_deg: 90, heading_deg: 0}}

topology:
  graphs:
    ring: {kind: undirected_ring}
  graph: ring

delays:
  tau_max: 2
  default_tau: 1

sim: {duration: 45.0, plant: ideal}
