"""Spinning the graph in this process: one executor per node on its own thread, and glibc malloc tuning
for processes that move 3.4 MB images."""

from __future__ import annotations

import sys
import threading

__all__ = ["MALLOC_TUNING", "Spinners", "malloc_env", "tune_malloc"]


class Spinners:
    """One executor per node (:func:`fluo_common.ros.executors.make_executor`), each on its own thread.

    One executor for the whole graph rebuilds a wait set of every node's entities for each callback
    and lets one slow callback (a 3 MB image, a marker decode) hold up everyone's queue; separate
    executors keep each node's wait set small and each node's callbacks flowing on their own (the GIL
    still serialises Python, but waiting happens outside it). Within a node callbacks stay serial.

    Parameters
    ----------
    context : rclpy.Context
        The run's context.

    Attributes
    ----------
    errors : list of str
        ``"node: Error: message"`` of every callback that raised (the node keeps being served).
    """

    def __init__(self, context):
        self._context = context
        self._stop = threading.Event()
        self._items: list[tuple] = []  # (node, executor, thread)
        self.errors: list[str] = []

    def add(self, node) -> None:
        """Give ``node`` its own executor and start spinning it."""
        from fluo_common.ros.executors import make_executor

        ex = make_executor(self._context, node=node)
        ex.add_node(node)
        th = threading.Thread(target=self._spin, args=(ex, node), name=f"spin-{node.get_name()}",
                              daemon=True)
        self._items.append((node, ex, th))
        th.start()

    def _spin(self, ex, node) -> None:
        name = node.get_name()
        while not self._stop.is_set() and self._context.ok():
            try:
                ex.spin_once(timeout_sec=0.1)
            except Exception as exc:  # a callback raised: report it (summary, stderr), keep serving
                if self._stop.is_set():
                    return
                self.errors.append(f"{name}: {exc.__class__.__name__}: {exc}")
                status = getattr(node, "status", None)  # and on /fluo/status, as the node's own error
                if callable(getattr(status, "error", None)):
                    try:
                        status.error(f"callback failed: {exc.__class__.__name__}: {exc}")
                    except Exception:
                        pass
                if len(self.errors) <= 20:
                    print(f"fluo run: node {name}: callback failed: {exc.__class__.__name__}: {exc}",
                          file=sys.stderr)

    def stop(self) -> None:
        """Stop every thread and shut the executors down (the nodes stay, for their summaries)."""
        self._stop.set()
        for _, _, th in self._items:
            th.join(timeout=5.0)
        for node, ex, _ in self._items:
            ex.remove_node(node)
            ex.shutdown(timeout_sec=2.0)


#: glibc malloc settings for processes that move 3.4 MB images (also passed to --processes children as
#: MALLOC_*_ environment variables). By default every buffer over 128 kB is a fresh mmap, so each copy
#: of a frame (DDS history, reader, the Python bytes) page-faults and zeroes 3.4 MB; keeping such
#: buffers on the heap made an in-process image hand-over 3.5x cheaper (6.1 -> 1.75 ms per frame).
MALLOC_TUNING = {"MMAP_THRESHOLD": 32 << 20, "TRIM_THRESHOLD": 256 << 20, "TOP_PAD": 64 << 20}
_MALLOPT = {"TRIM_THRESHOLD": -1, "TOP_PAD": -2, "MMAP_THRESHOLD": -3}


def tune_malloc() -> bool:
    """Apply :data:`MALLOC_TUNING` to this process (glibc only; elsewhere a no-op).

    Returns
    -------
    bool
        True if every setting was applied.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(name)
        return all(libc.mallopt(_MALLOPT[k], int(v)) == 1 for k, v in MALLOC_TUNING.items())
    except (OSError, AttributeError):
        return False


def malloc_env() -> dict[str, str]:
    """The same settings as environment variables, read by glibc when a child process starts.

    Returns
    -------
    dict
        ``MALLOC_<NAME>_`` -> value.
    """
    return {f"MALLOC_{k}_": str(v) for k, v in MALLOC_TUNING.items()}
