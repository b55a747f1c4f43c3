# hydraulic_ftc default configuration: the paper's Section 5 set-up.
# ROS 2 parameters file: read by `hydraulic-ftc simulate/check` and by every node
# (--ros-args --params-file). Doubles must be written with a decimal point.
# Values the paper does not give (rate, trajectory, initial state, neutral
# configuration, spool limit, tau_s, dp0) are choices; see the README.

/**:
  ros__parameters:
    rate_hz: 1000.0
    joint_names: [joint1, joint2]
    arm:
      model: two_link
      l1: 3.2        # [m]
      lc1: 1.6       # [m]
      l2: 2.6        # [m]
      lc2: 1.3       # [m]
      I1: 516.3      # [kg m^2]
      I2: 323.2      # [kg m^2]
      m1: 300.0      # [kg]
      m2: 220.0      # [kg]
      mp: 200.0      # payload [kg]
      a11: 0.4       # [m]
      a12: 0.4       # [m]
      a21: 0.4       # [m]
      a22: 0.4       # [m]
      h: 0.3         # [m]
      g: 9.8         # [m/s^2]; 0.0 for an arm in a horizontal plane
    hydraulics:
      beta_e: 6.013e+8   # [Pa]
      Ps: 1.034e+7       # [Pa]
      Pr: 0.0            # [Pa]
      kq: 4.835e-4       # Cd w / sqrt(rho) [m^2 / sqrt(kg/m^3)]
      A1: 2.463e-3       # [m^2]
      A2: 1.455e-3       # [m^2]
      V10: 7.239e-4      # [m^3] at neutral_positions
      V20: 5.021e-4      # [m^3] at neutral_positions
      Ctm: 3.0e-12       # [m^5/(N s)]
      dp0: 1.0e+4        # orifice-root regularisation [Pa] (choice)
      neutral_positions: [1.3, 2.7]   # q_ref [rad]: the initial configuration (choice)
    valve:
      tau_s: 0.0         # [s]; 0: xs = ks u, as in the paper's design (choice)
      ks: 1.0            # [m per command unit]
      xs_max: 1.0e-3     # spool travel limit [m] (choice)

plant_simulator:
  ros__parameters:
    initial_positions: [1.3, 2.7]     # [rad], at rest; the reference starts at [1.25, 2.75]
    initial_pressure_sum: 1.034e+7    # P1 + P2 [Pa] of the static equilibrium: Ps + Pr
    initial_pressures: []             # or [P1_1, P1_2, P2_1, P2_2] [Pa]
    substeps: 1                       # RK4 steps per control period

trajectory_generator:
  ros__parameters:
    kind: sine
    center: [1.25, 2.75]          # [rad], inside the band where the arm can hold itself
    amplitude: [0.1, 0.05]        # [rad]
    angular_frequency: [0.5, 0.5] # [rad/s]
    phase: [0.0, 0.0]             # [rad]
    waypoints: []                 # kind: waypoints -> [q1, q2, q1, q2, ...] [rad]
    durations: []                 # [s] per move

ftc_controller:
  ros__parameters:
    gains: [4.0, 9.0, 4.5]   # k1, k2, k3 (Section 5)
    alpha: 0.8               # alpha3; alpha1 = 4/7, alpha2 = 2/3 by Lemma 2; 1.0 = asymptotic baseline
    min_jacobian: 1.0e-3     # [m/rad]
    min_input_gain: 1.0      # [N/(s m)]

ftc_observer:
  ros__parameters:
    gains: [2.0, 5.0]            # l1, l2 (Section 5)
    sigma: 0.8888888888888888    # sigma1 = 8/9, sigma2 = 2 sigma - 1 = 7/9
    substeps: 1                  # RK4 steps per control period
