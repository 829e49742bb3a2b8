"""Exception hierarchy: one root, one class per failure kind."""


class NovaPlanError(Exception):
    """Root of every error the core raises on purpose."""


class ConfigError(NovaPlanError, ValueError):
    """A configuration value is out of its allowed range or unknown."""


class ModelLoadError(NovaPlanError):
    """A robot or scene model could not be built."""


class RenderError(NovaPlanError):
    """Offscreen rendering of the simulated camera is not possible on this machine."""


class CalibrationError(NovaPlanError):
    """Depth or hand calibration could not be computed from the data given."""


class TrackingError(NovaPlanError):
    """Point tracking or rigid-motion fitting failed."""


class PerceptionError(NovaPlanError):
    """An object could not be found in the observation."""


class GraspError(NovaPlanError):
    """No valid grasp could be found."""


class IKError(NovaPlanError):
    """Inverse kinematics did not converge within limits."""


class UnsafeTrajectory(NovaPlanError):
    """A trajectory failed a safety check and must not reach the robot.

    ``violations``: the safety check's typed records (``robot.safety.Violation``: sample index,
    joint, value, limit), empty when raised elsewhere.
    """

    def __init__(self, message: str, *, violations: tuple = ()) -> None:
        super().__init__(message)
        self.violations = tuple(violations)


class EpisodeAborted(NovaPlanError):
    """The supervisor (operator or API) aborted the episode."""


class BackendError(NovaPlanError):
    """A model backend returned an error or an unusable payload."""


class BackendTimeout(BackendError):
    """A model backend did not answer in time."""


class BackendUnavailable(BackendError):
    """A model backend cannot be reached (connection refused, DNS, closed socket)."""


class BackendContractError(BackendError):
    """A backend speaks another (e.g. older) version of its contract than this client."""


class BackendPayloadError(BackendError):
    """A backend answered with a payload that does not match its contract."""


class BackendJobNotFound(BackendError):
    """A backend does not know the job id it was asked about."""


class PlanningError(NovaPlanError):
    """The high-level planner could not produce a usable proposal set or plan."""


class GoalError(ConfigError):
    """A goal text the offline planner cannot use: words outside its grammar, or objects not in view."""
