# sim-harness fit of 12 record(s): position rms 6.3 cm over 300 windows of 2 s (stock parameters: 14.5 cm)
attitude_time_constant: 0.02
vel_p_acc: 0.6021
vel_d_acc: 0.8113
vel_i_acc: 0.0
