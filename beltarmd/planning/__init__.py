"""Planning: the trajectory problem, its solver, trajectory files, goal profiles."""

PROFILES = ("smooth", "energy", "time")   # goto motion profiles (beltarmd.planning.profiles); light to import
