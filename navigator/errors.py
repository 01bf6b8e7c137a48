"""Errors a user can act on: each says what was wrong, where, and what to do."""


class NavigatorError(Exception):
    """Base class: the message is shown to the user as is, without a traceback."""


class InputError(NavigatorError):
    """A file, annotation, option or stream the user gave cannot be used."""


class RobotError(NavigatorError):
    """The robot link failed, lied or refused; the robot has been held."""
