"""Initializer node: MoCap-based initial femur pose for every synced fluoroscopy frame (thesis 2.2).

    python -m fluo_init.nodes.initializer_node --ros-args -p session:=bags/sessions/walk
    initializer_node --ros-args -p session:=bags/sessions/walk -p shaft_method:=THI
"""

from __future__ import annotations

import json
import sys
import threading
from pathlib import Path

from geometry_msgs.msg import PoseStamped, TransformStamped
from rclpy.node import Node
from visualization_msgs.msg import MarkerArray

from fluo_common.frames import CAM, split_frame_id
from fluo_common.io.volume import read_volume
from fluo_common.ros.messages import (
    camera_from_msg,
    msg_to_markers,
    pose_msg_to_transform,
    transform_to_pose_msg,
)
from fluo_common.ros.node_main import run_node
from fluo_common.ros.params import declare_config
from fluo_common.ros.qos import deep_qos, qos_for
from fluo_common.ros.ready import report_frames
from fluo_common.ros.status import StatusReporter
from fluo_common.session import load_session
from fluo_init.pose import BoneModel, InitConfig, Initializer
from fluo_init.stream import FrameOutput, InitStream, StreamConfig

__all__ = ["InitializerNode", "main"]

ROLE = "initializer"


class InitializerNode(Node):
    """Publishes ``/init/pose`` (PoseStamped of ``T_cam_from_bone``, frame ``cam#<index>``, stamped with
    the exposure instant) for every ``/sync/markers`` frame, from the reference cubes (thesis 2.2.4)
    and the camera pose on ``/calib/camera``. Frames with missing markers are refused (named on
    ``/fluo/status``), never guessed. ``/register/pose`` feeds the depth-bias correction.

    Parameters
    ----------
    session : string
        Session folder (``session.yaml``; its ``leg`` and ``files.bone`` are used).
    shaft_method, construction, bone_axis, band_halfwidth_mm, band_centre_y_mm, fraction
        The fields of :class:`fluo_init.pose.InitConfig` but ``leg`` (the session's), same name, type
        and default (declared from the dataclass by :func:`fluo_common.ros.params.declare_config`):
        shaft_method AD_AP (THAD -> THAP) or THI; construction midpoint (both cubes at the
        epicondyle midpoint) or thesis; bone_axis auto (principal axis of the shaft part, with
        fallback) or ras_superior.
    bias_mode, bias_max_pairs, bias_keep, smoothing_time_constant_s, pending_max, keep_raw
        The fields of :class:`fluo_init.stream.StreamConfig` (same names, types and defaults, declared
        from the dataclass): depth-bias correction from registered frames (off, camera, rigid or depth; the
        pairs kept, unset = all; first or last), causal smoothing time constant (0 = off), frames kept
        while no camera has arrived, raw poses kept for pairing with registrations.
    summary_json : string, ""
        Write :meth:`summary` there at exit.
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("summary_json", "")
        p = self.get_parameter
        session_path = p("session").value
        if not session_path:
            raise ValueError("initializer: parameter 'session' (the session folder) is required")
        session = load_session(session_path)
        if session.bone_path is None:
            raise ValueError(f"{session.root / 'session.yaml'}: field 'files.bone' is missing: the "
                             "initializer needs the segmented femur")
        config = declare_config(self, InitConfig, values={"leg": session.leg})
        stream_config = declare_config(self, StreamConfig)
        bone = BoneModel.from_volume(read_volume(session.bone_path), config, source=session.bone_path)  # once
        self.stream = InitStream(Initializer(bone, config), stream_config)
        self.config = config
        self.summary_path = p("summary_json").value
        self._lock = threading.Lock()
        self._pub = self.create_publisher(PoseStamped, "/init/pose", qos_for("/init/pose"))
        self.status = StatusReporter(self, ROLE)
        self.status.set("bone_axis", bone.shaft.method)
        self.status.set("epicondylar_width_mm", round(bone.cube.length_mm, 2))
        if bone.shaft.reason:
            self.get_logger().info(f"bone shaft axis: RAS superior ({bone.shaft.reason})")
        # flow control (issue 4, replay graph): the sync releases up to ~25 sets at once after its clock
        # lock, and --fast bursts; a depth-10 reader queue loses the oldest silently. Depth is not matched.
        self._frames_seen = 0
        self.create_subscription(MarkerArray, "/sync/markers", self._on_markers, deep_qos("/sync/markers", 64))
        self.create_subscription(TransformStamped, "/calib/camera", self._on_camera, qos_for("/calib/camera"))
        self.create_subscription(PoseStamped, "/register/pose", self._on_registered, qos_for("/register/pose"))

    # ------------------------------------------------------------ callbacks: convert, call, publish
    def _on_markers(self, msg: MarkerArray) -> None:
        self._frames_seen += 1
        try:
            self._handle_markers(msg)
        finally:
            # done with it on receipt (a frame parked until the camera comes counts as finished): in --fast
            # this tells the replay we keep up, and lets it wait for our successor after a crash (issue 15)
            report_frames(self, self._frames_seen, 0)

    def _handle_markers(self, msg: MarkerArray) -> None:
        markers, stamp_ns, index = msg_to_markers(msg)
        if stamp_ns is None:
            # no marker visible at the exposure: the sync sends one DELETEALL marker carrying the frame id
            index = split_frame_id(msg.markers[0].header.frame_id)[1] if msg.markers else None
            with self._lock:
                self.stream.refuse(index, "no marker visible at the exposure (empty marker set)")
            self.status.increment("refused")
            self.status.warn(f"frame {index}: refused, no marker visible at the exposure (empty marker set)")
            return
        with self._lock:
            out = self.stream.add_markers(index, stamp_ns, markers)
        if out is None:
            self.status.set("pending_no_camera", self.stream.pending)
        else:
            self._emit(out)

    def _on_camera(self, msg: TransformStamped) -> None:
        try:
            T_cam_from_mocap, _ = camera_from_msg(msg)
            with self._lock:
                outs = self.stream.set_camera(T_cam_from_mocap)
        except ValueError as exc:
            self.status.error(f"/calib/camera ignored: {exc}")
            return
        self.status.increment("camera_updates")
        self.status.set("pending_no_camera", 0)
        for out in outs:
            self._emit(out)

    def _on_registered(self, msg: PoseStamped) -> None:
        T, _, index = pose_msg_to_transform(msg, child_frame="bone")
        if T.to_frame != CAM:
            self.status.warn(f"/register/pose in frame {T.to_frame!r} ignored (expected 'cam#<index>')")
            return
        with self._lock:
            used = self.stream.add_registered(index, T)
        if used:
            est = self.stream.bias.estimate
            self.status.set("bias_pairs", est.n_pairs)
            self.status.set("bias_offset_cam_mm", [round(float(v), 2) for v in est.offset_cam_mm])

    def _emit(self, out: FrameOutput) -> None:
        if not out.ok:
            self.status.increment("refused")
            for lab in out.missing:
                self.status.increment(f"missing:{lab}")
            self.status.warn(out.reason)
            return
        self._pub.publish(transform_to_pose_msg(out.T_cam_from_bone, out.stamp_ns, index=out.index))
        self.status.increment("published")

    # ------------------------------------------------------------ reporting
    def summary(self) -> dict:
        with self._lock:
            s = self.stream.summary()
        return {"role": ROLE, "shaft_method": self.config.shaft_method,
                "construction": self.config.construction, "bone_axis": self.config.bone_axis} | s

    def close(self) -> None:
        with self._lock:
            n = self.stream.refuse_pending()
        if n:
            self.get_logger().warning(f"{n} frame(s) refused at the end: no camera pose (/calib/camera) came")
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2))


def main(args=None):
    return run_node(InitializerNode, args)


if __name__ == "__main__":
    sys.exit(main())
