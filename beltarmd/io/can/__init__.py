"""CAN motor layer: the MIT-protocol codec (mit), bus-load arithmetic (busload), and the daemon's
multi-bus I/O (motors.MotorBus)."""
