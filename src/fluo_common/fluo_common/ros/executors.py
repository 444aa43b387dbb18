"""The executor every node of the graph spins on: rclpy's events executor unless told otherwise.

rclpy's ``SingleThreadedExecutor`` rebuilds a wait set of all the node's entities in Python for every
callback (~1-2 ms a wake-up measured here with the sync node's 3 subscriptions, 2 timers and 6
parameter services); the events executor (``rclpy.experimental.EventsExecutor``, C++, in rclpy since
Jazzy 7.1.4) queues the middleware's events and calls the callbacks directly. In a ``fluo run --fast``
of a full-resolution walk the callbacks' wake-ups were most of the graph's CPU time.

Choose with the environment variable :data:`EXECUTOR_ENV` (``events``, the default, or ``single``):
``fluo run --executor`` sets it for the nodes it starts, in its own process and in ``--processes``
children. An rclpy without the events executor falls back to ``single``, with a note on stderr.
"""

from __future__ import annotations

import os
import sys

__all__ = ["EXECUTOR_ENV", "EXECUTOR_KINDS", "executor_kind", "make_executor"]

EXECUTOR_ENV = "FLUO_EXECUTOR"
EXECUTOR_KINDS = ("events", "single")


def executor_kind(kind: str | None = None) -> str:
    """``kind``, else :data:`EXECUTOR_ENV`, else ``events``; an unknown name raises ``ValueError``."""
    k = (kind or os.environ.get(EXECUTOR_ENV) or "events").strip().lower()
    if k not in EXECUTOR_KINDS:
        raise ValueError(f"{EXECUTOR_ENV}={k!r}: the executor must be one of {', '.join(EXECUTOR_KINDS)}")
    return k


def make_executor(context=None, kind: str | None = None, *, node=None):
    """A new single-threaded executor of ``kind`` (see :func:`executor_kind`) on ``context``.

    A ``node`` whose class sets ``EXECUTOR = "single"`` always gets the ``SingleThreadedExecutor``:
    the events executor of rclpy 7.1.6 fails on raw subscriptions whose callback also takes the
    message info (``SystemError: null argument to internal routine``), which the MCAP recorder needs
    for the publication times.
    """
    from rclpy.executors import SingleThreadedExecutor

    if getattr(node, "EXECUTOR", None) == "single":
        return SingleThreadedExecutor(context=context)
    if executor_kind(kind) == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            print(f"note: this rclpy has no events executor; using SingleThreadedExecutor "
                  f"(set {EXECUTOR_ENV}=single to silence this)", file=sys.stderr)
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)
