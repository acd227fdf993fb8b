"""The daemon's queries (zenoh keys ``beltarm/<arm_id>/<name>``), named once. ``COMMANDS`` change the arm
and carry the client's id: the daemon remembers its answer to each client's last one
(``beltarmd.daemon.replies``), logs them (``beltarmd.daemon.events``) and a client can read a late answer
back (``beltarmd.client``). Imported by the control process too: nothing here imports zenoh."""

COMMANDS = ("enable", "disable", "estop", "reset", "goto", "run")
QUERIES = ("status", "goal", "list") + COMMANDS + ("record",)
