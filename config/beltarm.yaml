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
  # Teeth of the gear stages as published (docs/paper-data.md), for eq. (4)-(5): g from teeth.
  teeth: {n1: 16, n2: 16, n3: 24, n4: 24, n5_in: 48, n5_out: 24, n6: 48, n7_in: 48, n7_out: 28,
          n8: 42, n9_in: 24, n9_out: 20, n10_in: 24, n10_out: 20, n11: 20, n12: 20}

# ---------------------------------------------------------------- belt chains for stiffness (paper §IV, eq. 14)
# Per motor, the belts from the motor wheel (stage 1) to the joint. k_i = kappa_i / free_length_i,
# 1/kbar = sum_i 1/k_i * prod_{l<i} (r_in_l / r_out_l)^2, k_j = r0^2 kbar.
# CHOSEN values (lengths and radii are not published): HTD-5M belts (5 mm pitch, r = n p / 2 pi);
# kappa = the paper's 335.5 and 196.75 read as kN per unit strain (N); the first free length picked from
# the geometry and the last one solved so that K_mu = diag(476.3, 264.35, 106.5, 106.5) Nm/rad, which
# is what the paper's K_theta^build implies (docs/paper-data.md).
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
# MIT "mini cheetah" protocol. The protocol carries no scale: each motor maps the frame's integers with the
# ranges in ITS OWN FLASH, so a motor type states them as the firmware's menu names them (`beltarmd check`
# prints the values to enter in each motor's menu; docs/hardware.md). Built-in types:
#   beltarm-6nm: firmware bgkatz-7 (bgkatz/motorcontrol since July 2023: 7-byte replies with a voltage byte),
#     P_MAX 25 rad, V_MAX 200 rad/s (the paper trajectory drives m2 at 135 rad/s), KP_MAX 500, KD_MAX 5,
#     I_MAX 40 A x KT 0.2 Nm/A x GR 1 = +-8 Nm, can_timeout_s 0.025 (CAN_TIMEOUT 1000 cycles)
#   ak80-6-v2: firmware cubemars-8 (8-byte replies: temperature, error code), P_MAX 12.5, V_MAX 50, T_MAX 12
# Add others under motor_types (firmware: bgkatz-6 | bgkatz-7 | cubemars-8):
#   motor_types: {my-motor: {firmware: bgkatz-7, P_MAX: .., V_MAX: .., KP_MAX: .., KD_MAX: .., I_MAX: .., KT: .., GR: ..,
#                            can_timeout_s: 0.025}}
# Each motor may state `direction: -1` (default 1): mounted or wired the other way round than S says
# (`beltarmd calibrate` checks every motor's direction and names the one to change).
motor_types: {}                   # none beyond the built-in types above
motors:
  - {name: m1, bus: can0, can_id: 1, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3, direction: 1}
  - {name: m2, bus: can0, can_id: 2, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3, direction: 1}
  - {name: m3, bus: can1, can_id: 3, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3, direction: 1}
  - {name: m4, bus: can1, can_id: 4, type: beltarm-6nm, torque_limit_Nm: 6.0, rotor_inertia_kgm2: 1.2e-4, viscous_friction_Nms: 1.0e-3, direction: 1}
buses:                            # unixcan: the simulated arm's wires (beltarmd.io.can.unixcan), hosted by
  can0: {interface: unixcan, channel: can0, bitrate: 1000000}    # `beltarm sim`, which beltarmd starts
  can1: {interface: unixcan, channel: can1, bitrate: 1000000}    # itself; socketcan for the real arm

# ---------------------------------------------------------------- control
control:
  rate_hz: 1000
  joint_lower_rad: [-3.3, -3.0, -2.4, -3.2]       # joint 2 swings to -2.90 rad in the paper's trajectory
  joint_upper_rad: [ 3.3,  3.0,  2.4,  3.2]
  joint_stop_margin_rad: 0.1                       # the mechanical stops (the plant's stiff stops) lie this far beyond
  max_velocity_rad_s: [3.0, 4.0, 6.0, 8.0]          # ruckig moves (goto, approach); within the 6 Nm motors
  max_acceleration_rad_s2: [10.0, 15.0, 30.0, 40.0]
  max_jerk_rad_s3: [100.0, 150.0, 300.0, 400.0]
  hold_kp_Nm_rad: [450.0, 300.0, 60.0, 30.0]      # joint-space PD at the held pose
  hold_kd_Nms_rad: [2.0, 1.2, 0.25, 0.12]
  damping_kd_Nms_rad: [3.0, 2.0, 0.4, 0.2]          # FAULT: pure damping before DISABLED
  trajectory_dir: trajectories                     # relative to this file
  recording_dir: recordings                        # the record query writes here only (bare names; not created)
  extra_trajectory_dirs: []                        # run may name files in these too
  # the daemon (beltarmd): torque filter zeta = argmin ||W(S^T zeta - tau)||^2 + eps||zeta||^2, |zeta| <= limit
  filter_joint_weight: [1.0, 1.0, 1.0, 1.0]        # W (per joint torque error)
  filter_regularization: 1.0e-6                    # eps
  torque_rate_limit_Nm_s: null                     # optional |d zeta/dt| bound per motor (Nm/s), e.g. 2000.0
  deflection_compensation: true                    # theta = S^-1 (mu - K_mu^-1 zeta): remove belt stretch
  damping_time_s: 0.5                              # FAULT: damping this long, then motors off
  realtime_priority: 80                            # SCHED_FIFO priority where permitted (0: don't ask)
  cpu: -1                                          # core to pin the loop thread to (-1: the last core)
  lock_memory: true                                # mlockall(MCL_CURRENT | MCL_FUTURE) where permitted
  reply_timeout_s: 1.2e-3                          # replies are due this long after the commands went out (at the
                                                   # end of a tick; read at the next one's start, which waits for
                                                   # late ones at most 0.4 periods): two commands and two replies
                                                   # on a 1 Mbit/s bus take 0.45-0.5 ms of wire time alone
                                                   # (busload), then the motors' reaction
  send_phase_us: 300.0                             # the commands go out this long after each deadline (at once when
                                                   # the tick's compute took longer): each motor acts, and samples,
                                                   # at the same phase of every period whatever the compute took
                                                   # (0: at once; then the compute's spread shakes the plant)
  spin_us: 250.0                                   # wake-up: sleep until this long before each deadline, then spin
                                                   # on the clock (a VM wakes from sleep p99 ~250 us late; 0: plain
                                                   # sleep, for a real-time kernel that wakes in time)
  command_delay_ticks: 1                           # a command computed in tick k acts from tick k+1:
                                                   # references are taken 1 tick ahead, the state predicted
  velocity_filter_hz: 250.0                        # first-order low-pass on theta_dot: keeps the delayed loop
                                                   # off the rotor/belt modes (0: off)
  motor_damping_Nms_rad: [0.2, 0.2, 0.2, 0.2]      # the motors' own kd (MIT), about mu_dot_ref = S theta_dot_ref:
                                                   # collocated, undelayed damping of the light rotors on the belts
  motor_stiffness_Nm_rad: [2.0, 2.0, 2.0, 2.0]     # the motors' own kp (MIT) about the predicted motor angle:
                                                   # a controller that dies leaves a hold there (0: none)
  tracking_feedback: belt_lqr                      # TRACKING: the file's belt-aware TVLQR gains + observer (belt_lqr;
                                                   # a file without them: pd), u_ff + K (x_ref - x) with K = the
                                                   # hold PD gains (pd), the file's rigid iLQR gains (ilqr), or none
  feedforward_correction: true                     # TRACKING: add ID_physical - ID_planned + rotor torques to u_ff
  tracking_feedforward: true                       # TRACKING: use the trajectory's u_ff (false: PD-only baseline)

zenoh:
  mode: peer
  listen: [local]                   # local: a Unix socket only this user reaches ($XDG_RUNTIME_DIR/beltarm/zenoh.sock,
                                    # else /tmp/beltarm-<uid>/; a directory not this user's own, 0700, is refused);
                                    # open it to every local process with ["tcp/127.0.0.1:7447"], to a network with
                                    # tls/HOST:PORT and security.access_control
  connect: []
  multicast_scouting: false
  state_decimation: 1               # publish beltarm/<arm_id>/state every Nth tick
  query_timeout_s: 2.0              # clients (beltarmctl): how long to wait for a reply

# ---------------------------------------------------------------- safety (the daemon's fault detection)
safety:
  missing_reply_ticks: 10           # FAULT when a motor has not replied for this many ticks in a row ...
  missing_reply_time_s: 0.02        # ... spanning at least this long (s): one stalled tick is not a silent motor
  max_reply_loss_fraction: 0.2      # FAULT when a motor's replies (missing, late, corrupt, out of range) are lost
  reply_loss_window_s: 1.0          # ... more often than this within a window this long; below, each tick that
                                    #     used a motor's last value is flagged in the state ("reply missing")
  path_tolerance_rad: 0.3           # MOVING/TRACKING and |theta - theta_ref| exceeds this: the goal is aborted ...
  path_tolerance_action: hold       # ... and the arm holds where it is (hold), or faults (fault: damping, off)
  goal_tolerance_rad: 0.01          # a goto is reached when every joint is within this of the goal ...
  goal_settle_time_s: 1.0           # ... at most this long after the move ends
  overrun_streak_limit: 50          # FAULT after this many missed deadlines in a row
  client_liveliness: hold           # hold | ignore: a commanding client's liveliness token vanishes
  goal_rate_limit_hz: 50.0          # goto/run arriving faster than this are refused
  query_rate_limit_hz: 200.0        # well-formed queries (all but estop) beyond this rate are not forwarded to the loop
  client_query_rate_limit_hz: 100.0 # ... and beyond this rate from one client id (the payload's "client"; none: one shared id)
  max_motor_temperature_C: 80.0     # FAULT above this motor temperature
  enable_valid_reply_ticks: 50      # enable only once every motor has answered validly this many ticks in a row
  enable_wait_s: 2.0                # an enable waits up to this long for those replies (motors booting), then is refused naming them

# ---------------------------------------------------------------- CAN motor layer (beltarmd.io.can)
can:
  reply_can_id: 0               # motors reply to the master id, their own id in byte 0
  load_warn_fraction: 0.7       # worst-case bus load (max bit stuffing) that warns ...
  load_max_fraction: 1.0        # ... and that refuses to start (beltarmd check shows the figures)
  bus_silent_after_s: 0.05      # no frame at all on a bus for this long: bus_state() says "silent"
  replies_truncated: true       # the firmware truncates reply values (up to one quantum low): decode at the centre

# ---------------------------------------------------------------- simulated motors + FMU plant (beltarm sim)
sim:
  fmu: null                     # null: built from this description (beltarmd.plant.ensure_fmu); or a path
  initial_joint_angles_rad: [0.0, 0.0, 0.0, 0.0]
  temperature_C: 30.0
  encoder_offset_seed: null     # null: the encoders read the plant's motor angles (a calibrated arm); an
                                #   integer: unknown single-turn offsets from this seed (beltarmd calibrate)
  supply_voltage_V: 24.0        # the voltage byte of 7-byte replies
  peak_current_torque: false    # bgkatz-7: the torque field is the peak current since the last command
  flipped_motors: []            # motor indices wired the other way round (for beltarmd calibrate to find)
  faults:                       # all off; beltarm sim options and SimHost.set_faults change them
    drop_fraction: 0.0
    delay_s: 0.0
    silent_motors: []
    corrupt_fraction: 0.0
    out_of_range_fraction: 0.0
    unknown_id_fraction: 0.0
    bus_off: []
    blocked_joint: null
    seed: 0

# ---------------------------------------------------------------- planned goals (the planner process)
planning:
  default_profile: smooth       # a goto without profile
  knot_s: 0.016                 # iLQR knot spacing (s); the tick samples it every period
  time_budget_s: 0.5            # planning longer than this: budget_fallback
  budget_fallback: smooth       # ... the smooth move, or refuse the goal
  time_margin: 0.1              # time profile: this fraction of each motor's torque kept free
  energy_loss_weight: 10.0      # energy profile: weight of the motors' braking loss (J) in the iLQR refinement

# ---------------------------------------------------------------- calibration (beltarmd calibrate)
# The encoders' offsets, written by `beltarmd calibrate` (docs/hardware.md, bring-up). The daemon refuses to
# enable motors without a file that matches this configuration on real buses, and on a simulated arm with
# sim.encoder_offset_seed or sim.flipped_motors; the default simulated arm needs none.
calibration:
  file: null                    # relative to this file, e.g. beltarm.calibration.yaml
  reference_joint_angles_rad: [0.0, 0.0, 0.0, 0.0]   # the pose calibrate reads: the arm hanging, links vertical

# ---------------------------------------------------------------- security (who may move the arm)
# Off by default: the daemon listens on loopback only (zenoh.listen). For a real deployment give every
# party a certificate signed by one CA, switch the endpoints to tls/HOST:PORT and list who may do what
# (by certificate common name); see beltarmd.io.zenoh_security. Relative paths: from this file.
security:
  tls:
    root_ca_certificate: null     # CA that signed every certificate (PEM); all three set = mutual TLS
    certificate: null             # this daemon's certificate (PEM)
    private_key: null             # ... and its key
  access_control:
    enabled: false                # zenoh ACL, default deny: needs tls
    operators: []                 # certificate CNs that may command (enable, goto, run, reset, ...)
    viewers: []                   # CNs that may only read (state, status, list, alive) and estop
    routers: []                   # CNs of routers in front (they enforce the clients' rules)
  allow_open: false               # true: listen beyond loopback without access_control (anyone who reaches it commands the arm)
