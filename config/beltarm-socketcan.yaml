# The real arm: config/beltarm.yaml with its buses on SocketCAN can0/can1. Bring the interfaces up first:
#   ip link set can0 type can bitrate 1000000 && ip link set can0 up
#   ip link set can1 type can bitrate 1000000 && ip link set can1 up
# Then: beltarmd --config config/beltarm-socketcan.yaml. Nothing else changes.
extends: beltarm.yaml
buses:
  can0: {interface: socketcan, channel: can0, bitrate: 1000000}
  can1: {interface: socketcan, channel: can1, bitrate: 1000000}
