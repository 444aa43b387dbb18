"""The verdict of a benchmark on its goal (issue 13), shared by the latency, recorder, replay and
segmentation benchmarks.

Every goal is a ratio of two quantities measured in the same run (or of one measured quantity to fixed
physics, such as the 66.7 ms between two frames at 15 Hz), so that it means the same on any machine.
:func:`verdict` gives the fields every benchmark JSON carries: ``goal`` (the goal in words), ``ratio``
(what was measured), ``goal_limit``, ``goal_met`` and ``verdict`` (a plain sentence saying whether the goal
is met). :func:`say` writes that sentence to the pytest output, also under ``-q`` and when the test passes.
"""

from __future__ import annotations

import math


def verdict(name: str, goal: str, ratio: float | None, limit: float, *, below: bool, what: str) -> dict:
    """The goal fields of a benchmark JSON.

    Parameters
    ----------
    name : str
        The benchmark, as the sentence begins (e.g. ``"recorder"``).
    goal : str
        The goal in words, where it comes from included.
    ratio : float or None
        The measured ratio (None or NaN: not measured, the goal is not met).
    limit : float
        The goal's bound on the ratio.
    below : bool
        True: the goal is ``ratio < limit``; False: ``ratio >= limit``.
    what : str
        What the ratio is (``"recorder / bare writer throughput"``).

    Returns
    -------
    dict
        ``goal``, ``ratio``, ``goal_limit``, ``goal_met``, ``verdict``.
    """
    measured = ratio is not None and math.isfinite(ratio)
    met = measured and (ratio < limit if below else ratio >= limit)
    rel = "<" if below else ">="
    if not measured:
        sentence = f"{name}: goal NOT met on this machine: {what} was not measured (goal: {rel} {limit:g})."
    elif met:
        sentence = f"{name}: goal met: {what} = {ratio:.3g} {rel} {limit:g}."
    else:
        sentence = (f"{name}: goal NOT met on this machine: {what} = {ratio:.3g}, "
                    f"the goal is {rel} {limit:g}.")
    return {"goal": goal, "ratio": float(ratio) if measured else None, "goal_limit": limit,
            "goal_met": bool(met), "verdict": sentence}


def say(capfd, *lines: str) -> None:
    """Write ``lines`` to the terminal, past pytest's output capture (shown under ``-q`` too).

    ``capfd``, not ``capsys``: capsys puts a stream without a file descriptor in ``sys.stderr``, and
    rclpy's EventsExecutor calls ``faulthandler.enable()``, which needs one.
    """
    with capfd.disabled():
        print()
        for line in lines:
            print(line)
