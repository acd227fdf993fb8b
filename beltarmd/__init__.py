"""beltarmd: controller for a belt-driven 4-DOF arm (Stoeffler et al.).

Data flow, one sub-package per stage:
  description (config, URDF, belt graph) -> model (transmission, stiffness, dynamics, vibration modes)
  -> planning (offline iLQR, trajectory library) -> control (tracking, QP torque filter, goals)
  -> io (CAN, zenoh) -> daemon.  The plant (fmu/, beltarmd.plant builds it) stands apart.
"""
__version__ = "0.1.0"
