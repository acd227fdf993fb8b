"""The arm's joint count, defined once: four revolute joints in a chain, driven by four motors through the
belts (the structure matrix S is N_JOINTS x N_JOINTS). Every module that sizes an array by it imports it
from here; the URDF and the configuration are checked against it (``beltarmd.description``)."""

N_JOINTS = 4
