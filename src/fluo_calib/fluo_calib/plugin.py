"""What fluo_calib plugs into the application (entry points of its ``setup.py``).

Light on purpose: the application imports this module to list roles and verbs, so it names the node,
the CLI and the evaluations as strings and imports nothing but :mod:`fluo_common.plugins`.
"""

from __future__ import annotations

from fluo_common.plugins import ORDER_CALIBRATION, CommandSpec, RoleSpec

__all__ = ["CALIBRATE_VERB", "CALIBRATION_ROLE", "PROJECTION_EVAL", "SYNC_EVAL"]

#: Role ``calibration``: calibrated intrinsics and the camera pose from the tube cluster (/calib/*).
CALIBRATION_ROLE = RoleSpec(
    node="fluo_calib.nodes.calibration_node:CalibrationNode",
    order=ORDER_CALIBRATION,
    help="camera calibration and tube-cluster updates (/calib/camera_info, /calib/camera)",
    reads_mocap=True,  # follows the tube cluster on /mocap/markers
)

#: ``fluo calibrate BOX_SESSION``.
CALIBRATE_VERB = CommandSpec("fluo_calib.cli", "camera calibration from a box session")

#: ``fluo eval sync PENDULUM_SESSION``.
SYNC_EVAL = CommandSpec("fluo_calib.evaluate_sync",
                        "temporal synchronisation on a pendulum session (thesis 2.1.2, 3.1.1)")

#: ``fluo eval projection SESSION``.
PROJECTION_EVAL = CommandSpec("fluo_calib.evaluate_projection",
                              "marker projection with the updated camera (thesis 3.1.2)")
