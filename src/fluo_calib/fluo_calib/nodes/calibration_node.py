"""Calibration node: the calibrated camera on ``/calib/camera_info`` and ``/calib/camera`` (latched).

    python -m fluo_calib.nodes.calibration_node --ros-args -p session:=bags/sessions/pendulum
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo
from visualization_msgs.msg import MarkerArray

from fluo_calib.calibration_file import load_calibration
from fluo_calib.session_camera import CameraTracker, TrackerConfig, camera_for_session, intrinsics_for_trial
from fluo_common.frames import XRAY_DETECTOR
from fluo_common.io.c3d import read_c3d
from fluo_common.ros.messages import camera_to_msg, intrinsics_to_camera_info, markers_from_cdr
from fluo_common.ros.node_main import run_node
from fluo_common.ros.params import declare_config
from fluo_common.ros.qos import deep_qos, qos_for
from fluo_common.ros.status import StatusReporter
from fluo_common.session import load_session

__all__ = ["CalibrationNode", "main"]

ROLE = "calibration"
#: Depth of the /mocap/markers reader: ``fluo run --fast`` paces the MoCap replay by the sync and the slow
#: stages, not by this node, so it may fall behind; with 300 a 10 s walk's --processes run once lost 53 of its
#: 1080 frames mid-run on two loaded cores (found by counting C3D frame numbers, as ``dropped`` now
#: does). 12 s of frames at 100 Hz (~3 MB).
MOCAP_QUEUE_DEPTH = 1200


class CalibrationNode(Node):
    """Publishes the session's calibrated X-ray camera and follows the tube marker cluster.

    * ``/calib/camera_info`` (latched): calibrated intrinsics, focal length for the session's SID
      (``/fluoro/camera_info`` stays the nominal geometry).
    * ``/calib/camera`` (latched): ``T_mocap_from_cam`` (frame_id ``mocap``, child ``cam``), at start
      and whenever the tube cluster seen on ``/mocap/markers`` moved the source by more than
      ``move_threshold_mm`` / ``move_threshold_deg`` (thesis 2.1.4).
    * ``/fluo/status``: cluster fit residual, updates, refusals. A missing tube marker or a poor fit
      refuses the update and the last good camera stays published (the status says so).

    Parameters
    ----------
    session : string
        Session folder; its ``calibration.file`` is loaded.
    calibration : string, ""
        Calibration file overriding the session's.
    initial_from_c3d : bool, True
        Compute the starting camera from the session's C3D tube cluster (else the calibration's).
    window, move_threshold_mm, move_threshold_deg, max_rms_mm, min_frames
        The fields of :class:`fluo_calib.session_camera.TrackerConfig` (same names, types and defaults,
        declared from the dataclass): the median window of marker frames, the move beyond which a new
        camera is published (0.3 mm marker noise on a ~30 cm cluster jitters the camera by ~0.05 deg
        frame to frame; the median removes most of it), the fit residual above which an update is
        refused.
    sid_model : string, "ratio"
        How the calibration's SID error carries over to this session's SID (``offset`` | ``ratio``).
    summary_json : string, ""
        Write :meth:`summary` there on close.
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("calibration", "")
        self.declare_parameter("initial_from_c3d", True)
        self.declare_parameter("sid_model", "ratio")
        self.declare_parameter("summary_json", "")
        p = self.get_parameter
        tracker_config = declare_config(self, TrackerConfig)
        self.session_path = p("session").value
        if not self.session_path:
            raise ValueError("calibration: parameter 'session' (the session folder) is required")
        self.summary_path = p("summary_json").value
        self.status = StatusReporter(self, ROLE)
        self._info_pub = self.create_publisher(CameraInfo, "/calib/camera_info", qos_for("/calib/camera_info"))
        self._cam_pub = self.create_publisher(TransformStamped, "/calib/camera", qos_for("/calib/camera"))
        self.published = {"/calib/camera_info": 0, "/calib/camera": 0}
        self.problems: list[str] = []
        self._last_refusal = ""
        self.frames_in = 0
        self.dropped = 0
        self._last_index: int | None = None
        self.tracker: CameraTracker | None = None
        self.intrinsics = None
        self.sid_mm = None

        session = load_session(self.session_path)
        cal_path = p("calibration").value or (str(session.calibration_file) if session.calibration_file else "")
        self.calibration_file = cal_path
        if not cal_path:
            self._problem("error", f"{session.root}: no calibration (calibration.file in session.yaml); "
                          "nothing published")
            self._subscribe_idle()
            return
        try:
            cal = load_calibration(cal_path)
        except (ValueError, OSError) as exc:
            self._problem("error", f"calibration not loaded: {exc}")
            self._subscribe_idle()
            return
        sid_model = p("sid_model").value
        self.intrinsics, self.sid_mm = intrinsics_for_trial(cal, sid_mm=session.sid_mm,
                                                            pixel_spacing_mm=session.pixel_spacing_mm,
                                                            sid_model=sid_model)
        self.tracker = CameraTracker(cal, labels=list(cal.tube_labels or session.tube_markers),
                                     config=tracker_config)
        start = cal.T_cam_from_mocap
        if bool(p("initial_from_c3d").value):
            try:
                sc = camera_for_session(session, read_c3d(session.c3d_path), calibration=cal, sid_model=sid_model,
                                        max_rms_mm=tracker_config.max_rms_mm)
                start = sc.T_cam_from_mocap
                if sc.tube is not None:
                    self.status.set("tube_rms_mm", round(sc.tube.rms_mm, 4))
            except (ValueError, OSError, KeyError) as exc:
                self._problem("warn", f"starting camera from the calibration itself: {exc}")
        self.tracker.current = start
        self.tracker.updates = 1
        stamp = self.get_clock().now().nanoseconds
        self._info_pub.publish(intrinsics_to_camera_info(self.intrinsics, stamp, frame=XRAY_DETECTOR))
        self.published["/calib/camera_info"] += 1
        self._publish_camera(start, stamp)
        self.status.set("sid_used_mm", round(self.sid_mm, 3))
        self.status.set("calibration_file", cal_path)
        # flow control (issue 4, replay graph): --fast sends up to 1.5 s of 100 Hz frames in a burst; a
        # depth-10 reader queue loses the oldest silently. Depth is not part of QoS matching.
        # raw: parsed from the CDR (markers_from_cdr), ~15x cheaper than deserialising 100 Hz MarkerArrays; it was
        # the graph's second CPU consumer after the registration (6.8 s of a 10 s walk's --processes run)
        self.create_subscription(MarkerArray, "/mocap/markers", self._on_markers,
                                 deep_qos("/mocap/markers", MOCAP_QUEUE_DEPTH), raw=True)

    def _subscribe_idle(self) -> None:
        """Without a calibration, still subscribe to ``/mocap/markers`` (raw, taken and dropped): the role
        declares that it reads them (``reads_mocap``), and the MoCap replay waits for every such reader
        before its first frame; a reader that never came made the whole graph wait for the replay's
        start timeout (30 s, issue 15)."""
        self.create_subscription(MarkerArray, "/mocap/markers", lambda _raw: None,
                                 deep_qos("/mocap/markers", MOCAP_QUEUE_DEPTH), raw=True)

    def _problem(self, level: str, message: str) -> None:
        self.problems.append(message)
        (self.status.error if level == "error" else self.status.warn)(message)

    def _publish_camera(self, T_cam_from_mocap, stamp_ns: int) -> None:
        self._cam_pub.publish(camera_to_msg(T_cam_from_mocap, stamp_ns))
        self.published["/calib/camera"] += 1
        self.status.set("camera_updates", self.published["/calib/camera"])

    # ------------------------------------------------------------ callback: convert, core, publish
    def _on_markers(self, raw: bytes) -> None:
        try:
            markers, stamp, index = markers_from_cdr(raw)
        except ValueError as exc:
            self.status.warn(f"/mocap/markers not usable: {exc}")
            return
        self._count_frame(index)
        if stamp is None:
            return
        ev = self.tracker.update(markers)
        if ev.tube is not None and ev.tube.ok:
            self.status.set("tube_rms_mm", round(ev.tube.rms_mm, 4))
        if ev.refused:
            self.status.set("refusals", self.tracker.refusals)
            if ev.refused != self._last_refusal:
                self._problem("warn", ev.refused)
                self._last_refusal = ev.refused
            return
        self._last_refusal = ""
        if ev.publish:
            self._publish_camera(ev.T_cam_from_mocap, stamp)

    def _count_frame(self, index: int | None) -> None:
        """Count the MoCap frames taken and the ones missing between two consecutive C3D frame numbers (a
        reader queue that overflowed: ``--fast`` does not wait for this node), reported as ``dropped``."""
        self.frames_in += 1
        if index is not None and self._last_index is not None and index > self._last_index + 1:
            gap = index - self._last_index - 1
            self.dropped += gap
            self.status.warn(f"/mocap/markers: {gap} frame(s) before C3D frame {index} never reached the "
                             f"calibration ({self.dropped} in all)")
        self._last_index = index  # (an empty set carries no number: no gap is counted across it)

    def summary(self) -> dict:
        t = self.tracker
        return {
            "calibration_file": self.calibration_file, "published": dict(self.published),
            "sid_used_mm": self.sid_mm,
            "camera_position_mm": None if t is None else t.current.inverse().t_mm.tolist(),
            "tube_rms_mm": None if t is None or t.last_update is None else t.last_update.rms_mm,
            "refusals": 0 if t is None else t.refusals, "problems": list(self.problems),
            "mocap_frames": self.frames_in, "dropped": self.dropped,
        }

    def close(self) -> None:
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2, default=float))


def main(args=None):
    return run_node(CalibrationNode, args)


if __name__ == "__main__":
    sys.exit(main())
