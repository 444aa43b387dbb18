"""The graph's node registry: role -> ``"module:Class"``, in start order (nodes.md).

Later issues add their nodes here. A role whose module does not import yet is skipped by the runner
with a note. ``PROCESS_MODULES`` names the runnable module (``python -m``) of a role when it is not the
module of the class.
"""

from __future__ import annotations

import importlib
from collections import OrderedDict

__all__ = ["NODES", "OPTIONAL_ROLES", "PROCESS_MODULES", "REPLAY_ROLES", "load_node_class", "process_module"]

NODES: OrderedDict[str, str] = OrderedDict(
    [
        ("mocap_replay", "fluo_mocap_bringup.nodes.mocap_replay_node:MocapReplayNode"),
        ("fluoro_replay", "fluo_mocap_bringup.nodes.fluoro_replay_node:FluoroReplayNode"),
        ("sync", "fluo_mocap_bringup.nodes.sync_node:SyncNode"),
        ("calibration", "fluo_calib.nodes.calibration_node:CalibrationNode"),
        ("initializer", "fluo_init.nodes.initializer_node:InitializerNode"),
        ("segmentation", "fluo_segment.nodes.segmentation_node:SegmentationNode"),
        ("recorder", "fluo_mocap_bringup.ros.recorder:RecorderNode"),
    ]
)

#: Roles started only on request (``--record`` adds the recorder).
OPTIONAL_ROLES = ("recorder",)
#: Roles that produce the streams; the run ends when they are done.
REPLAY_ROLES = ("mocap_replay", "fluoro_replay")
#: role -> module to run with ``python -m`` when it differs from the class's module.
PROCESS_MODULES = {"recorder": "fluo_mocap_bringup.nodes.recorder_node"}


def load_node_class(role: str):
    """Import the class of ``role``.

    Raises
    ------
    KeyError
        Unknown role (the message lists the known ones).
    ModuleNotFoundError
        The role's module is not part of this build yet.
    """
    if role not in NODES:
        raise KeyError(f"unknown node role {role!r}; roles: {', '.join(NODES)}")
    module_name, _, cls_name = NODES[role].partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, cls_name)


def process_module(role: str) -> str:
    """Module that runs ``role`` alone (``python -m <module> --ros-args ...``)."""
    return PROCESS_MODULES.get(role, NODES[role].partition(":")[0])
