"""The one ``main()`` every node module uses, so each node runs alone from a plain entry script::

    python -m fluo_mocap_bringup.nodes.sync_node --ros-args -p session:=bags/sessions/walk
"""

from __future__ import annotations

import sys

__all__ = ["freeze_heap", "run_node"]


def freeze_heap() -> None:
    """Move every object alive now (modules, the nodes, a session's arrays) out of the cyclic garbage
    collector's reach (``gc.freeze``), once a graph is built.

    The collector's full passes walk every tracked object: with numpy, scipy and pydicom imported that
    is some hundred thousand objects, which the 100 Hz streams made it walk again and again (about a
    tenth of a ``--fast`` run's CPU, all of it holding the GIL). Objects made later are collected as
    usual. A process that builds graphs again and again (tests, ``fluo run`` called as a function)
    calls ``gc.unfreeze()`` once a graph is torn down, so its nodes can be collected."""
    import gc

    gc.collect()
    gc.freeze()


def run_node(node_cls, args: list[str] | None = None, *, multithreaded: bool = False) -> int:
    """``rclpy.init``, construct ``node_cls()``, spin until Ctrl-C or the node calls ``rclpy.shutdown``.

    ``--help`` prints the node class docstring (its parameters) without starting ROS. The executor is
    :func:`fluo_common.ros.executors.make_executor`'s (``FLUO_EXECUTOR``), or a multi-threaded one.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    from fluo_common.ros.executors import make_executor
    from fluo_common.ros.params import ConfigParameterError, check_declared, override_names
    from fluo_common.ros.ready import announce_ready

    argv = list(sys.argv if args is None else ["node", *args])
    if any(a in ("-h", "--help") for a in argv[1:] if a != "--ros-args") and "--ros-args" not in argv[:2]:
        print((node_cls.__doc__ or node_cls.__name__).strip())
        return 0
    rclpy.init(args=argv)
    node = None
    try:
        node = node_cls()
        announce_ready(node)  # the MoCap replay of a run waits for every node's "ready"
        try:
            check_declared(node, override_names(argv, node.get_name()))  # ROS drops a misspelt -p silently
        except ConfigParameterError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        executor = MultiThreadedExecutor() if multithreaded else make_executor(node=node)
        executor.add_node(node)
        freeze_heap()
        # spin_once in a loop, not spin(): under spin() of rclpy's events executor the nodes' own threads
        # (the replay loops) never ran and each process sat at 60 % CPU; spin_once waits as it should
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
