"""CAN motor layer: the MIT-protocol codec (mit), bus-load arithmetic (busload), the daemon's multi-bus
I/O (motors.MotorBus), the emulated wire (unixcan) and python-can's wall-clock stamps (stamps)."""
