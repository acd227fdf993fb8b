"""Control: the modes' laws, trajectory tracking, the torque-limit filter, goals."""

FEEDBACKS = ("pd", "ilqr", "none", "belt_lqr")   # a run's tracking feedback: the hold PD gains, the trajectory's
# iLQR gains, none, or its belt-aware TVLQR gains with their observer (tracking.BeltStateFeedback); light to import
