# The arm on SocketCAN vcan0/vcan1 (the VM of tools/hil-vcan): config/beltarm.yaml with its buses
# moved and, for emulation, the control loop slowed down (Python runs 20-30 times slower under TCG).
# For the real arm the same override with channel can0/can1 (after
#   ip link set can0 type can bitrate 1000000 && ip link set can0 up   (and can1))
# and without the motor_types, control and safety lines is the whole change (config/beltarm-socketcan.yaml); nothing else differs.
extends: beltarm.yaml
buses:
  can0: {interface: socketcan, channel: vcan0, bitrate: 1000000}
  can1: {interface: socketcan, channel: vcan1, bitrate: 1000000}
# At 50 Hz the motors' CAN timeout (25 ms, bgkatz's CAN_TIMEOUT 1000 cycles) is shorter than the two periods
# a missed deadline leaves between commands: the motors would go limp (the config refuses it). Emulated
# motors flashed with CAN_TIMEOUT 10000 cycles (0.25 s, 12 periods); a motor that stops answering still
# faults on the daemon's own watchdog (safety.missing_reply_ticks).
motor_types:
  beltarm-6nm: {can_timeout_s: 0.25}
control:
  rate_hz: 50               # lowered for emulation: the guest's daemon + simulator keep 20 ms ticks
  spin_us: 0.0              # no spinning before each deadline: under emulation the spin is CPU the VM lacks
  reply_timeout_s: 0.024    # 1.2 periods, as at 1 kHz: the simulator answers in ms under emulation
  lock_memory: false        # mlockall faults in every mapped page over the VM's 9p root: 30 s there
  # The arm's hold gains need >= 500 Hz (at 100 and 250 Hz they oscillate: measured with the simulated
  # arm, natively); at 50 Hz these lower ones hold and reach goals within the goal tolerance.
  hold_kp_Nm_rad: [15.0, 10.0, 2.0, 1.0]
  hold_kd_Nms_rad: [0.15, 0.1, 0.02, 0.01]
  # the motor-side hold about the angle predicted one period ahead: over 20 ms that prediction is too
  # coarse (lock-step at 50 Hz, the HIL trajectory: rms 11.8 mrad without, 26.4 with kp 2 Nm/rad)
  motor_stiffness_Nm_rad: [0.0, 0.0, 0.0, 0.0]
safety:
  # Under emulation the guest stalls for tens of ms (its timers run on the host's emulator thread): the
  # simulated motors' replies then come late in bursts, 10-30 % of them in a 50-tick window where the host
  # is busy (tools/hil-vcan's loop figures and CPU use). A window of late replies is the guest's, not a
  # failing bus; a silent motor still faults after safety.missing_reply_ticks (the HIL's fault step).
  max_reply_loss_fraction: 0.5
  # The whole guest stalls at times: every motor silent and the loop itself at 10-25 Hz, for up to 500 ms
  # in 12 HIL runs (states.npy of tools/hil-vcan, motor_fresh). A motor silent for 10 ticks spanning 1 s
  # is a silent motor; one silent for half a second beside the other three is the guest.
  missing_reply_time_s: 1.0
  # A deadline the guest misses (9-15 % of them at 50 Hz) leaves the motors on their last command for
  # another 20 ms: the low hold gains above settle such kicks in about a second, to within 10-30 mrad.
  goal_tolerance_rad: 0.03
  goal_settle_time_s: 2.0
