"""All exceptions of livevln, in one place (misuse by the caller versus bad input from a peer)."""


class LiveVLNError(Exception):
    """Base class of every error raised by livevln."""


class LocalProtocolError(LiveVLNError):
    """The caller fed the runtime core an event that is not legal in its current phase."""


class RemoteProtocolError(LiveVLNError):
    """A peer (navigator, server, robot) sent something that breaks its contract."""


class RobotError(LiveVLNError):
    """A robot's call failed or did not answer in time; the episode ends with the robot halted."""


class ConfigError(LiveVLNError):
    """A configuration or profile is invalid; the message names the offending field."""


class ProfileError(ConfigError):
    """A profile file is missing, unreadable or has an invalid field (named in the message)."""


class EpisodeError(LiveVLNError, ValueError):
    """An episode file or entry is invalid; the message names the episode and the field."""


class SceneCompileError(LiveVLNError, RuntimeError):
    """MuJoCo refused a generated scene; the message carries its seed."""
