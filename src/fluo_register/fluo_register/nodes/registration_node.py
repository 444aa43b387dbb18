"""Registration node: the femur pose refined against each image, ``/register/pose`` and ``/register/overlay``.

    python -m fluo_register.nodes.registration_node --ros-args -p session:=bags/sessions/walk
    registration_node --ros-args -p session:=bags/sessions/walk -p metric:=sm -p start:=tracking
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image

from fluo_common.frames import CAM
from fluo_common.io.dicom import exposure_time_ms
from fluo_common.ros.messages import (
    camera_info_to_intrinsics,
    image_to_msg,
    msg_to_image,
    pose_msg_to_transform,
    transform_to_pose_msg,
)
from fluo_common.ros.node_main import run_node
from fluo_common.ros.params import declare_config
from fluo_common.ros.qos import deep_qos, qos_for
from fluo_common.ros.ready import report_frames
from fluo_common.ros.status import StatusReporter
from fluo_common.ros.work_queue import WorkQueue, counting_reporters
from fluo_common.session import load_session
from fluo_register.metrics import parse_metric
from fluo_register.model import session_model
from fluo_register.optimise import RegisterConfig
from fluo_register.overlay import overlay_mono8, silhouette_mask
from fluo_register.stream import FrameJob, RegisterStream, StreamConfig, StreamTally

__all__ = ["RegistrationNode", "main"]

ROLE = "registration"


class RegistrationNode(Node):
    """Registers the bone model to every ``/sync/image`` that has an ``/init/pose`` (thesis 2.2.5) and
    publishes ``/register/pose`` (``T_cam_from_bone``, frame ``cam#<index>``, the image's stamp),
    ``/register/overlay`` (the frame with the registered outline, mono8) and its quality on
    ``/fluo/status``.

    The bone model loads once. Callbacks only convert and join by acquisition index
    (:class:`fluo_register.stream.RegisterStream`); a ready frame goes to the shared bounded worker queue
    (:class:`fluo_common.ros.work_queue.WorkQueue`): when it is full the oldest waiting frame is dropped,
    counted and named on ``/fluo/status``. A frame that never becomes ready (no initial pose: markers
    missing; no mask for ``sm``) is listed in the summary with what it waited for.

    Parameters
    ----------
    session : string
        Session folder (``files.bone``: the segmented femur, the same model as the initializer's).
    metric, bounds, coarse_scale, fine_scale, depth_starts_mm, fine_fraction, fine_restarts, restart_dofs, xtol,
    ftol, max_evals_stage, curvature_rise, depth_halfwidth_ok_mm, ...
        The fields of :class:`fluo_register.optimise.RegisterConfig` (same names, types, defaults; every
        field is a parameter).
    start, tracking_max_gap, tracking_window, tracking_depth, tracking_fallback, young_kick_deg, keep, exposure_ms,
    smear_wait_s
        The fields of :class:`fluo_register.stream.StreamConfig`; ``start:=tracking`` and
        ``start:=corrected`` need ``worker_count:=1`` (tracking starts from the last frames' registered
        poses and kicks the first frames of a track; corrected corrects each initial pose by the offset
        of the earlier frames' good results). ``exposure_ms`` (default -1: the fluoroscopy's DICOM header,
        ExposureTimeInuS or ExposureTime; none there: no smear, said on ``/fluo/status``; 0: no smear) smears every
        rendering by the bone's image motion during the exposure, which holds each frame until the next
        frame's initial pose has come (:mod:`fluo_register.stream`).
    queue_size : int, 64
        Ready frames waiting for the worker before the oldest is dropped.
    overlay : bool, true
        Publish ``/register/overlay``.
    worker_index, worker_count : int, 0 / 1
        Several registration nodes on one stream: this one takes frames with
        ``index % worker_count == worker_index``; with ``start:=init`` the split does not change results.
    summary_json : string, ""
        Write :meth:`summary` there at exit.
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("queue_size", 64)
        self.declare_parameter("overlay", True)
        self.declare_parameter("worker_index", 0)
        self.declare_parameter("worker_count", 1)
        self.declare_parameter("summary_json", "")
        p = lambda name: self.get_parameter(name).value  # noqa: E731
        session_path = str(p("session"))
        if not session_path:
            raise ValueError("registration: parameter 'session' (the session folder) is required")
        session = load_session(session_path)
        config = declare_config(self, RegisterConfig)
        stream_config = declare_config(self, StreamConfig)
        self.worker_index, self.worker_count = int(p("worker_index")), max(1, int(p("worker_count")))
        if not 0 <= self.worker_index < self.worker_count:
            raise ValueError(f"worker_index must be in 0..{self.worker_count - 1}, got {self.worker_index}")
        if stream_config.start in ("tracking", "corrected") and self.worker_count > 1:
            raise ValueError(f"start:={stream_config.start} needs worker_count:=1 (it uses the earlier frames' "
                             "results, which another worker registers); use start:=init with several workers")
        t0 = time.perf_counter()
        sm = session_model(session, config.metric)  # once: the CT for the image metrics when there is one
        self.get_logger().info(f"bone model {sm.source}: {sm.model.n_voxels} voxels in "
                               f"{time.perf_counter() - t0:.1f} s")
        self.model_source = sm.source
        header_ms, self.exposure_source = None, "parameter exposure_ms"
        if stream_config.exposure_ms < 0:
            try:
                header_ms, where = exposure_time_ms(session.fluoro_path)
                self.exposure_source = (f"DICOM header of {where.name}" if header_ms is not None else
                                        f"none: {where.name} has no ExposureTime (set exposure_ms)")
            except ValueError as exc:
                self.exposure_source = f"none: {exc}"
        # the metric's lengths for the session's detector pixels (a full-size 0.32 mm frame gets 4x the pixels of
        # the defaults' 1.28 mm ones)
        self.stream = RegisterStream(sm.model, config, stream_config, T_bone_from_model=sm.T_bone_from_model,
                                     exposure_ms=header_ms, pixel_mm=float(np.mean(session.pixel_spacing_mm)))
        self.config = config
        self.tally = StreamTally()
        self.publish_overlay = bool(p("overlay"))
        self.summary_path = str(p("summary_json"))
        self._lock = threading.Lock()
        self.counts = {"images": 0, "init_poses": 0, "masks": 0, "skipped_other_worker": 0, "dropped": 0,
                       "published": 0, "failed": 0}

        self.status = StatusReporter(self, ROLE)
        self.status.set("metric", config.metric)
        self.status.set("bounds", config.bounds)
        self.status.set("start", stream_config.start)
        self.status.set("exposure_ms", self.stream.exposure_ms)
        self.status.set("exposure_source", self.exposure_source)
        if self.exposure_source.startswith("none"):
            self.status.warn(f"no motion smear: exposure time {self.exposure_source}")
        self._pose_pub = self.create_publisher(PoseStamped, "/register/pose", qos_for("/register/pose"))
        self._overlay_pub = self.create_publisher(Image, "/register/overlay", qos_for("/register/overlay"))
        # the sync releases bursts (see the segmentation node): deep reader queues
        self.create_subscription(Image, "/sync/image", self._on_image, deep_qos("/sync/image", 64))
        self.create_subscription(PoseStamped, "/init/pose", self._on_init, deep_qos("/init/pose", 64))
        if "sm" in parse_metric(config.metric):
            self.create_subscription(Image, "/segment/mask", self._on_mask, deep_qos("/segment/mask", 64))
        self.create_subscription(CameraInfo, "/calib/camera_info", self._on_camera_info,
                                 qos_for("/calib/camera_info"))
        on_drop, on_error = counting_reporters(self.status, self.counts, self._lock, "registration")
        self._frames_seen = 0  # every /sync/image message, for the --fast backpressure report
        self._queue = WorkQueue(self._work, maxsize=max(1, int(p("queue_size"))), name="registration-worker",
                                identify=lambda j: j.index, on_drop=on_drop, on_error=on_error,
                                on_finished=self._report_frames)
        if self.stream.exposure_ms > 0:  # frames held for the next initial pose are let go in time: on
            # the steady clock, since the replay's /clock stops with the replay (and the last frame waits)
            self.create_timer(0.1, self._on_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _report_frames(self) -> None:
        """Frames finished with on /fluo/progress (registered, failed, dropped, another worker's, or parked
        until their inputs come): the MoCap replay of ``fluo run --fast`` holds back while too many wait in
        the work queue (issue 15)."""
        with self._lock:
            seen = self._frames_seen
            outstanding = self._queue.outstanding() + self.stream.held
        report_frames(self, seen - outstanding, outstanding)

    # ------------------------------------------------------------ callbacks: convert, join, enqueue
    def _mine(self, index: int | None) -> bool:
        if index is None:
            self.status.warn("message without an acquisition index ignored (frame_id '<frame>#<index>')")
            return False
        if index % self.worker_count != self.worker_index:
            self.counts["skipped_other_worker"] += 1
            return False
        return True

    def _enqueue(self, jobs: list[FrameJob], *, report: bool = False) -> None:
        for j in jobs:
            self._queue.put(j)
        if jobs or report:
            self._report_frames()  # at once: a --fast replay must see a burst arrive, not only its end

    def _on_image(self, msg: Image) -> None:
        # reported in any case: a parked or undecodable frame counts as finished with for --fast pacing
        self._enqueue(self._take_image(msg), report=True)

    def _take_image(self, msg: Image) -> list[FrameJob]:
        """Count, decode and join one /sync/image; the frames it makes ready."""
        with self._lock:
            self._frames_seen += 1
        try:
            image, stamp_ns, index = msg_to_image(msg)
        except ValueError as exc:
            self.status.error(f"/sync/image not decodable: {exc}")
            return []
        with self._lock:
            self.counts["images"] += 1
            if not self._mine(index):
                return []
            frame = msg.header.frame_id.partition("#")[0] or "xray_detector"
            return self.stream.add_image(index, stamp_ns, image, frame)

    def _on_init(self, msg: PoseStamped) -> None:
        T, stamp_ns, index = pose_msg_to_transform(msg, child_frame="bone")
        if T.to_frame != CAM:
            self.status.warn(f"/init/pose in frame {T.to_frame!r} ignored (expected 'cam#<index>')")
            return
        with self._lock:
            self.counts["init_poses"] += 1
            # another worker's frame still counts for its neighbours' smear
            mine = self._mine(index)
            if index is None:
                return
            jobs = self.stream.add_init(index, T, stamp_ns, mine=mine)
        self._enqueue(jobs)

    def _on_tick(self) -> None:
        busy = not self._queue.idle()
        with self._lock:
            jobs = self.stream.tick(busy=busy)
        self._enqueue(jobs)

    def _on_mask(self, msg: Image) -> None:
        try:
            mask, _, index = msg_to_image(msg)
        except ValueError as exc:
            self.status.error(f"/segment/mask not decodable: {exc}")
            return
        with self._lock:
            self.counts["masks"] += 1
            if not self._mine(index):
                return
            jobs = self.stream.add_mask(index, mask)
        self._enqueue(jobs)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            K = camera_info_to_intrinsics(msg)
        except ValueError as exc:
            self.status.error(f"/calib/camera_info ignored: {exc}")
            return
        with self._lock:
            jobs = self.stream.set_intrinsics(K)
        self.status.increment("camera_updates")
        self._enqueue(jobs)

    # ------------------------------------------------------------ worker
    def _work(self, job: FrameJob) -> None:
        res, how = self.stream.run(job)
        with self._lock:
            self.tally.add(job.index, res, how, job)
        self.status.increment(f"quality:{res.quality}")
        if not res.ok:
            self.status.warn(f"frame {job.index}: not registered: {res.reason}")
            return
        if res.quality == "poor":
            self.status.warn(f"frame {job.index}: registration quality poor "
                             f"({', '.join(res.quality_basis.get('issues', []))}; bounds hit {list(res.on_bound)}, "
                             f"depth +-{res.quality_basis['depth_halfwidth_mm']} mm, knee in view "
                             f"{res.quality_basis.get('knee_in_view')})")
        try:
            self._pose_pub.publish(transform_to_pose_msg(res.T_cam_from_bone, job.stamp_ns, index=job.index))
            if self.publish_overlay:
                K = self.stream.registrar_for(job.image.shape).intrinsics
                sil = silhouette_mask(self.stream.model, res.T_cam_from_bone @ self.stream.T_bone_from_model, K)
                self._overlay_pub.publish(image_to_msg(overlay_mono8(job.image, sil), job.stamp_ns,
                                                       frame=job.frame_id, index=job.index))
            with self._lock:
                self.counts["published"] += 1
        except Exception as exc:  # context shut down at exit
            self.status.error(f"frame {job.index}: publish failed: {exc}")
            return
        self.status.set("published", self.counts["published"])
        self.status.set("s_per_frame", round(float(np.mean(self.tally.seconds[-20:])), 3))

    # ------------------------------------------------------------ runner API
    def pending(self) -> int:
        """Ready frames waiting for the worker (not the one in work)."""
        return self._queue.pending()

    def idle(self) -> bool:
        """No ready frame waits, none is held for the smear and none is in work (the runner waits for this
        before it ends a run)."""
        with self._lock:
            held = self.stream.held
        return not held and self._queue.idle()

    def summary(self) -> dict:
        q = self._queue.stats
        with self._lock:
            return {"role": ROLE, "metric": self.config.metric, "bounds": self.config.bounds,
                    "model": self.model_source,
                    "start": self.stream.stream.start, "exposure_ms": self.stream.exposure_ms,
                    "exposure_source": self.exposure_source, **self.counts, **self.tally.summary(),
                    "dropped_indices": list(q.dropped_ids), "discarded_at_exit": q.discarded,
                    "max_queue": q.max_depth, "busy_s": round(q.busy_s, 3),
                    "never_ready": self.stream.never_ready + self.stream.waiting(),
                    # frames with an initial pose and no registered pose, with why (not lost to fluo run)
                    "answered_frames": {str(f["index"]): f["reason"] for f in self.tally.frames if not f["ok"]}}

    def close(self) -> None:
        self._queue.stop(timeout_s=5.0)
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2, default=float))


def main(args=None):
    return run_node(RegistrationNode, args)


if __name__ == "__main__":
    sys.exit(main())
