# beltarmd arm description: the belt-driven 4-DOF fruit-picking arm of Stoeffler et al.
# Units are SI unless a key says otherwise (rad, m, kg, Nm, Nm/rad, N, Hz, bit/s).
# Every key is validated on load (beltarmd.description.config); unknown keys are errors.

arm_id: arm1

# ---------------------------------------------------------------- rigid-body model
robot:
  urdf: beltarm.urdf              # relative to this file
  payload_kg: 1.0                 # point mass at the URDF's tool frame
  tool_frame: tool
  ee_inertia_scale: 10.0          # planning only: end-effector rotational inertia x10 (paper §VI-B)

# ---------------------------------------------------------------- belt routing graph (paper §III, Fig. 2b/3)
# Bodies are the vertices of Fig. 3 (0 = ground). Each non-ground body has one bearing: the body it
# turns on and the axis label; "pitch" axes are normal to the planar schematic, "roll" is the wrist axis.
# Belts are the dashed edges: the two wheels with their teeth on this belt (double wheels name the
# side used) and the carrier body that holds both axles, i.e. the fundamental circuit (a, b)(c) of eq. (2).
# Coaxial relations (eq. 3) follow from the bearings; the bevel differential gives the loop closures.
transmission:
  axes: {I: pitch, II: pitch, III: pitch, IV: pitch, V: pitch, VI: roll, M1: pitch}
  bodies:
    1:  {name: motor_wheel_1, on_body: 0,  axis: M1}
    2:  {name: motor_wheel_2, on_body: 0,  axis: II}
    3:  {name: motor_wheel_3, on_body: 0,  axis: II}
    4:  {name: motor_wheel_4, on_body: 0,  axis: II}
    5:  {name: base_idler_5,  on_body: 0,  axis: I}
    6:  {name: link_1,        on_body: 0,  axis: II}
    7:  {name: idler_7,       on_body: 6,  axis: IV}
    8:  {name: link_2,        on_body: 6,  axis: III}
    9:  {name: elbow_wheel_9, on_body: 6,  axis: III}
    10: {name: elbow_wheel_10, on_body: 6, axis: III}
    11: {name: bevel_in_11,   on_body: 8,  axis: V}
    12: {name: bevel_in_12,   on_body: 8,  axis: V}
    13: {name: wrist_cage_13, on_body: 8,  axis: V}
    14: {name: wrist_roll_14, on_body: 13, axis: VI}
  belts:
    - {wheels: [1, 5],  teeth: [16, 48], carrier: 0}
    - {wheels: [5, 6],  teeth: [24, 48], carrier: 0}
    - {wheels: [2, 7],  teeth: [16, 48], carrier: 6}
    - {wheels: [7, 8],  teeth: [28, 42], carrier: 6}
    - {wheels: [3, 9],  teeth: [24, 24], carrier: 6}
    - {wheels: [4, 10], teeth: [24, 24], carrier: 6}
    - {wheels: [9, 11], teeth: [20, 20], carrier: 8}
    - {wheels: [10, 12], teeth: [20, 20], carrier: 8}
  bevel_differentials:
    - {carrier: 8, inputs: [11, 12], cage: 13, output: 14, teeth_input: 20, teeth_output: 20}
  motor_bodies: [1, 2, 3, 4]      # mu_j is the bearing angle of these bodies
  joint_bodies: [6, 8, 13, 14]    # theta_i is the bearing angle of these bodies
  # Teeth of the gear stages as published (PAPER-DATA.md), for eq. (4)-(5): g from teeth.
  teeth: {n1: 16, n2: 16, n3: 24, n4: 24, n5_in: 48, n5_out: 24, n6: 48, n7_in: 48, n7_out: 28,
          n8: 42, n9_in: 24, n9_out: 20, n10_in: 24, n10_out: 20, n11: 20, n12: 20}

# ---------------------------------------------------------------- belt chains for stiffness (paper §IV, eq. 14)
# Per motor, the belts from the motor wheel (stage 1) to the joint. k_i = kappa_i / free_length_i,
# 1/kbar = sum_i 1/k_i * prod_{l<i} (r_in_l / r_out_l)^2, k_j = r0^2 kbar.
# CHOSEN values (lengths and radii are not published): HTD-5M belts (5 mm pitch, r = n p / 2 pi);
# kappa = the paper's 335.5 and 196.75 read as kN per unit strain (N); the first free length picked from
# the geometry and the last one solved so that K_mu = diag(476.3, 264.35, 106.5, 106.5) Nm/rad, which
# is what the paper's K_theta^build implies (PAPER-DATA.md).
belt_chains:
  - motor_radius_m: 0.0127324     # 16 teeth
    stages:
      - {kappa_N: 335500.0, free_length_m: 0.050}
      - {kappa_N: 335500.0, free_length_m: 0.016048, r_in_m: 0.0381972, r_out_m: 0.0190986}  # wheel 5: 48/24
  - motor_radius_m: 0.0127324     # 16 teeth
    stages:
      - {kappa_N: 335500.0, free_length_m: 0.060}
      - {kappa_N: 335500.0, free_length_m: 0.049594, r_in_m: 0.0381972, r_out_m: 0.0222817}  # wheel 7: 48/28
  - motor_radius_m: 0.0190986     # 24 teeth
    stages:
      - {kappa_N: 196750.0, free_length_m: 0.400}
      - {kappa_N: 196750.0, free_length_m: 0.190179, r_in_m: 0.0190986, r_out_m: 0.0159155}  # wheel 9: 24/20
  - motor_radius_m: 0.0190986     # 24 teeth
    stages:
      - {kappa_N: 196750.0, free_length_m: 0.400}
      - {kappa_N: 196750.0, free_length_m: 0.190179, r_in_m: 0.0190986, r_out_m: 0.0159155}  # wheel 10: 24/20

# ---------------------------------------------------------------- motors and buses
# MIT "mini cheetah" protocol; each type's ranges map the frame's integers linearly onto [min, max].
# Built-in types: beltarm-6nm (the arm's own motor: p +-12.5 rad, v +-65 rad/s, kp 0..500, kd 0..5,
# t +-8 Nm) and ak80-6-v2 (p +-12.5, v +-50, kp 0..500, kd 0..5, t +-12). Add others under motor_types:
#   motor_types: {my-motor: {p_range: [..], v_range: [..], kp_range: [..], kd_range: [..], t_range: [..]}}
motors:
  - {name: m1, bus: can0, can_id: 1, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3}
  - {name: m2, bus: can0, can_id: 2, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3}
  - {name: m3, bus: can1, can_id: 3, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3}
  - {name: m4, bus: can1, can_id: 4, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3}
buses:
  can0: {interface: virtual, channel: can0, bitrate: 1000000}
  can1: {interface: virtual, channel: can1, bitrate: 1000000}

# ---------------------------------------------------------------- control
control:
  rate_hz: 1000
  joint_lower_rad: [-3.3, -2.9, -2.4, -3.2]
  joint_upper_rad: [ 3.3,  2.9,  2.4,  3.2]
  max_velocity_rad_s: [6.0, 8.0, 10.0, 10.0]
  max_acceleration_rad_s2: [40.0, 60.0, 80.0, 80.0]
  max_jerk_rad_s3: [800.0, 1200.0, 1600.0, 1600.0]
  hold_kp_Nm_rad: [300.0, 200.0, 40.0, 20.0]      # joint-space PD at the held pose
  hold_kd_Nms_rad: [6.0, 4.0, 0.8, 0.4]
  damping_kd_Nms_rad: [3.0, 2.0, 0.4, 0.2]          # FAULT: pure damping before DISABLED
  trajectory_dir: trajectories                     # relative to this file

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
  multicast_scouting: false
  state_decimation: 1
