"""The one ``main()`` every node module uses, so each node runs alone from a plain entry script::

    python -m fluo_mocap_bringup.nodes.sync_node --ros-args -p session:=bags/sessions/walk
"""

from __future__ import annotations

import sys

__all__ = ["run_node"]


def run_node(node_cls, args: list[str] | None = None, *, multithreaded: bool = False) -> int:
    """``rclpy.init``, construct ``node_cls()``, spin until Ctrl-C or the node calls ``rclpy.shutdown``.

    ``--help`` prints the node class docstring (its parameters) without starting ROS.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor

    argv = list(sys.argv if args is None else ["node", *args])
    if any(a in ("-h", "--help") for a in argv[1:] if a != "--ros-args") and "--ros-args" not in argv[:2]:
        print((node_cls.__doc__ or node_cls.__name__).strip())
        return 0
    rclpy.init(args=argv)
    node = None
    try:
        node = node_cls()
        executor = MultiThreadedExecutor() if multithreaded else SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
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
