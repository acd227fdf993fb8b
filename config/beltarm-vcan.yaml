# The arm on SocketCAN vcan0/vcan1 (the VM of tools/hil-vcan): config/beltarm.yaml with its buses
# moved and, for emulation, the control rate lowered (Python runs several times slower under TCG).
# For the real arm the same override with channel can0/can1 (after
#   ip link set can0 type can bitrate 1000000 && ip link set can0 up   (and can1))
# and without the control lines is the whole change; nothing else differs.
extends: beltarm.yaml
buses:
  can0: {interface: socketcan, channel: vcan0, bitrate: 1000000}
  can1: {interface: socketcan, channel: vcan1, bitrate: 1000000}
control:
  rate_hz: 100              # lowered for emulation (tools/hil-vcan)
  reply_timeout_s: 0.005    # the simulator answers in ms under emulation
