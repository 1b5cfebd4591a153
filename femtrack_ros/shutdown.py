"""Shutting down on a signal: which errors rclpy raises then, so that executables exit cleanly."""

from __future__ import annotations

import rclpy

#: How rcl words the error of a wait set made on a context already shut down.
_INVALID_CONTEXT = "the given context is not valid"


def is_shutdown_race(error: BaseException, context=None) -> bool:
    """Whether ``error`` is rclpy's race of a signal's shutdown with the executor making its wait set.

    rclpy's signal handler shuts the context down from another thread; if it
    does so after the executor checked the context and before it made its
    wait set, ``spin`` raises ``RCLError`` (a ``RuntimeError``) "failed to
    initialize wait set: the given context is not valid ..." instead of
    ``ExternalShutdownException`` (a known race: ros2/ros2cli#854,
    ros-visualization/rqt#357). Seen at the end of ``make benchmark-live``,
    when the node was stopped by SIGINT. It is a shutdown like the other.

    Parameters
    ----------
    error : BaseException
    context : rclpy.context.Context, optional
        The context spun (default: rclpy's default context).

    Returns
    -------
    bool
        ``True`` only for that error with the context shut down.
    """
    return (isinstance(error, RuntimeError) and _INVALID_CONTEXT in str(error)
            and not rclpy.ok(context=context))
