"""The package's errors: one base class, one subclass per kind of failure.

Every error a user can provoke with bad input is a :class:`CADPError`. The ones that are about a
bad value also derive from :class:`ValueError`, so code that already catches ``ValueError``
(gymnasium's checkers, stable-baselines3) keeps working.
"""

from __future__ import annotations

__all__ = [
    "CADPError",
    "InvalidActionError",
    "WrapperOrderError",
    "InvalidObstacleError",
    "InvalidResetOptionsError",
    "InvalidSceneError",
    "StartInCollisionError",
    "StartOutsideJointLimitsError",
    "GoalUnreachableError",
    "ScenarioSamplingError",
    "DatasetError",
    "DatasetNotFoundError",
    "DatasetFormatError",
    "DatasetMismatchError",
    "ExecutorError",
    "WorkerDiedError",
]


class CADPError(Exception):
    """Base class of every error raised by cadp_gym."""


class InvalidObstacleError(CADPError, ValueError):
    """An obstacle description is malformed (unknown type, bad size, non-finite pose, ...)."""


class InvalidSceneError(CADPError, ValueError):
    """A scene description is malformed (not a mapping, too many obstacles, ...)."""


class InvalidActionError(CADPError, ValueError):
    """An action has the wrong shape or contains NaN/inf."""


class WrapperOrderError(CADPError, TypeError):
    """A safety wrapper sits outside a wrapper that changes the env's observations (it reads the
    obstacles from them): wrap the cadp_gym env first, the observation wrappers around it."""


class InvalidResetOptionsError(CADPError, ValueError):
    """``reset(options=...)`` holds an unknown key or a malformed value."""


class StartInCollisionError(InvalidResetOptionsError):
    """The requested start configuration is in contact with the scene."""


class StartOutsideJointLimitsError(InvalidResetOptionsError):
    """The requested start configuration has a joint outside its limits."""


class GoalUnreachableError(InvalidResetOptionsError):
    """The requested goal lies outside the robot's reachable workspace."""


class ScenarioSamplingError(CADPError, RuntimeError):
    """A scenario sampler could not draw a valid layout within its attempt budget."""


class DatasetError(CADPError):
    """A demonstration dataset is missing, malformed, corrupted or not the one asked for."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """No dataset at the given id or path."""


class DatasetFormatError(DatasetError, ValueError):
    """A dataset lacks a field, holds a value of the wrong shape, or cannot be read (corrupted)."""


class DatasetMismatchError(DatasetError, ValueError):
    """A dataset is valid but not what the caller asked for (another env, a held-out scenario)."""


class ExecutorError(CADPError, RuntimeError):
    """A batch of episodes could not be run: an unknown executor, or workers that kept dying."""


class WorkerDiedError(ExecutorError):
    """The worker processes died more often than the executor retries (e.g. out of memory every time)."""
