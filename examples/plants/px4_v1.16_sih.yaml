# sim-harness fit of 52 record(s): position rms 11.6 cm over 1269 windows of 2 s (base parameters: 16.6 cm)
attitude_time_constant: 0.2783
drag: 0.9902
