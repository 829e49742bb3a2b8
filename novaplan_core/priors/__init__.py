"""What an operator declares about a task's objects before the episode: block size, the FMB kit's CAD.

These are priors, not observations: the planner, perception and grasping read them as known
object models; the simulator builds its objects from the same numbers.
"""
