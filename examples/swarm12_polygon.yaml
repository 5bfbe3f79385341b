# A larger swarm: 12 agents on a rotating regular 12-gon (radius 2.5 m,
# 0.3 rad/s, 0.75 m/s tangential speed), 3-D state with the height channel
# under the protocol too, topology switching among an undirected ring, a
# directed ring and a star every 2 s, and delays of 0-4 samples drawn per
# ordered pair (seeded, so runs repeat). Gains from Algorithm 1 (k11 = 0).
swarm: swarm12
T: 0.05
axes: 3
gains: {k11: 0.0, k12: -1.0, k21: 1.0, k22: 2.0}

agents:   # agents without initial states start on their formation points;
  - {id: 1, initial: {p: [0.5, 0.0, 1.0], v: [0.0, 0.0, 0.0]}}   # agent 1 starts displaced
  - {id: 2}
  - {id: 3}
  - {id: 4}
  - {id: 5}
  - {id: 6}
  - {id: 7}
  - {id: 8}
  - {id: 9}
  - {id: 10}
  - {id: 11}
  - {id: 12}

formation:
  type: polygon
  radius: 2.5
  rotation_rate: 0.3
  center: [0.0, 0.0, 1.5]

topology:
  graphs:
    ring: {kind: undirected_ring}
    cycle: {kind: directed_ring}
    star: {kind: star, root: 1}
  schedule:
    - {graph: ring, duration: 2.0}
    - {graph: cycle, duration: 2.0}
    - {graph: star, duration: 2.0}

delays:
  tau_max: 4
  random: {low: 0, high: 4, seed: 12}

safety:
  geofence: {min: [-4.0, -4.0, 0.0], max: [4.0, 4.0, 3.0]}

sim: {duration: 40.0, plant: ideal}
