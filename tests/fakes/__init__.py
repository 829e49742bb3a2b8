"""In-process fakes of external services (GraspGen ZMQ server, robot controller file handoff)."""
