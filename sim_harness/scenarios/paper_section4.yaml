# The paper's Section 4 simulation (IET Control Theory & Applications 2020,
# doi 10.1049/iet-cta.2020.0183), exactly as docs/paper.md condenses it.
# Four agents in the X-Y plane, T = 0.05 s, 40 s, switching topology G1..G4
# (2.5 s each, repeating) and non-uniform delays of 1-3 samples.
swarm: paper4
T: 0.05
axes: 2
gains: {k11: -5.0, k12: -1.0, k21: 0.2, k22: 0.4}

agents:   # initial states x_i(0) = [p_x, v_x, p_y, v_y] of the paper, as p and v
  - {id: 1, name: uav1, initial: {p: [0.8, -0.4], v: [-0.1, 0.5]}}
  - {id: 2, name: uav2, initial: {p: [-0.7, 0.7], v: [0.0, -0.1]}}
  - {id: 3, name: uav3, initial: {p: [-0.5, -0.8], v: [0.5, 0.0]}}
  - {id: 4, name: uav4, initial: {p: [0.6, -0.7], v: [0.1, 0.2]}}

formation:
  type: circle          # h_i = r [cos(wt + (i-1) pi/2), sin(wt + (i-1) pi/2)]
  radius: 1.0
  omega: 3.14
  sampling: exact       # h_v(k) = (h_p(k+1) - h_p(k)) / T meets (10); 'literal' is the paper's text

topology:               # [i, j]: agent i hears agent j; all a_ij = 1
  graphs:
    G1: {edges: [[2, 1], [3, 2], [4, 3], [1, 4]]}            # directed ring
    G2: {edges: [[1, 2], [2, 3], [3, 4]], undirected: true}  # path 1-2-3-4
    G3: {edges: [[2, 1], [3, 1], [4, 1]]}                    # star from agent 1
    G4: {edges: [[1, 2], [3, 4]], undirected: true}          # two pairs (no spanning tree)
  schedule:
    - {graph: G1, duration: 2.5}
    - {graph: G2, duration: 2.5}
    - {graph: G3, duration: 2.5}
    - {graph: G4, duration: 2.5}
  repeat: true

delays:                 # samples; the paper prints tau_13 twice, the 2-4 pair is the one left (3)
  tau_max: 3
  symmetric: true
  tau:
    - [1, 2, 1]
    - [2, 3, 1]
    - [1, 3, 2]
    - [3, 4, 2]
    - [1, 4, 3]
    - [2, 4, 3]

safety:                 # the paper's circle needs ~3.1 m/s and ~9.9 m/s^2
  max_velocity: 3.5
  max_acceleration: 10.5
  max_tilt_deg: 50.0    # the circle's 9.86 m/s^2 needs ~45.1 deg of tilt, more than PX4's default 45 deg
                        # (MPC_TILTMAX_AIR): set MPC_TILTMAX_AIR to 50 on the vehicles as well

sim:
  duration: 40.0
  plant: ideal
