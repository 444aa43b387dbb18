"""Segmentation: femur mask of every ``/sync/image`` on ``/segment/mask``.

    python -m fluo_segment.nodes.segmentation_node --ros-args -p session:=bags/sessions/walk \\
        -p model:=runs/nnunet/nnUNet_results/Dataset501_Femur/nnUNetTrainerFluoCPU__nnUNetPlans__2d
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from visualization_msgs.msg import MarkerArray

from fluo_common.ros.messages import (
    camera_from_msg,
    camera_info_to_intrinsics,
    image_to_msg,
    msg_to_image,
    msg_to_markers,
)
from fluo_common.ros.node_main import run_node
from fluo_common.ros.params import declare_config
from fluo_common.ros.qos import deep_qos, qos_for
from fluo_common.ros.ready import report_frames
from fluo_common.ros.status import StatusReporter
from fluo_common.ros.work_queue import WorkQueue, counting_reporters
from fluo_segment.predict import PredictorConfig

__all__ = ["SegmentationNode", "main"]

ROLE = "segmentation"
MASK_VALUE = 255  # femur pixels in the mono8 mask; background 0
MARKER_SETS_KEPT = 64  # /sync/markers sets kept for frames still to come (bounded: oldest index out)


@dataclass(frozen=True)
class _Frame:
    """One ``/sync/image`` waiting for the worker."""

    image: np.ndarray
    stamp_ns: int
    index: int | None
    frame: str


class SegmentationNode(Node):
    """Segments the femur in each ``/sync/image`` and publishes ``/segment/mask`` (mono8, 255 = femur,
    same stamp, ``frame_id`` ``xray_detector#<acquisition index>`` of the image).

    The nnU-Net predictor (:class:`fluo_segment.predict.FemurSegmenter`) loads once in ``__init__``.
    The image callback only enqueues; one worker thread segments, isolates the target leg with the
    knee position projected from ``/sync/markers`` (same acquisition index) through ``/calib/camera``
    and ``/calib/camera_info`` (:mod:`fluo_segment.isolate`), and publishes. The queue is bounded
    (``queue_size``); when full the oldest waiting frame is dropped, counted in ``dropped`` and
    reported by index on ``/fluo/status`` (never silently).

    Parameters
    ----------
    session : string
        Session folder; gives the target leg (``leg`` of session.yaml) and the pixel spacing.
    model : string, ""
        nnU-Net model folder; empty = the ``FLUO_SEGMENT_MODEL`` environment variable, if set (handy with
        ``fluo run``, which passes only ``session``), else ``method`` decides.
    method : string, "auto"
        ``nnunet`` (needs ``model``), ``baseline`` (the CLASSICAL BASELINE, threshold + morphology) or
        ``auto`` (nnU-Net when ``model`` is set, else the baseline with a warning).
    folds : string, ""
        Comma-separated folds to use; empty = all in the model folder.
    checkpoint, device, threads, use_mirroring, tile_step_size
        The other fields of :class:`fluo_segment.predict.PredictorConfig`, same name, type and
        default (declared from the dataclass by :func:`fluo_common.ros.params.declare_config`).
    queue_size : int, 4
        Frames waiting for the worker before the oldest is dropped.
    isolate : bool, true
        Keep only the target femur (needs markers and calibration; otherwise the mask is kept whole).
    leg : string, ""
        Override the session's target leg (``left``/``right``).
    marker_wait_s : double, 0.2
        How long the worker waits for the frame's markers before segmenting without isolation.
    worker_index, worker_count : int, 0 / 1
        Several segmentation nodes on one topic: this one takes frames with
        ``index % worker_count == worker_index`` (results do not depend on the split).
    summary_json : string, ""
        Write :meth:`summary` there on close (``fluo run --processes`` collects it).
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("model", "")
        self.declare_parameter("method", "auto")
        self.declare_parameter("folds", "")
        self.declare_parameter("queue_size", 4)
        self.declare_parameter("isolate", True)
        self.declare_parameter("leg", "")
        self.declare_parameter("marker_wait_s", 0.2)
        self.declare_parameter("worker_index", 0)
        self.declare_parameter("worker_count", 1)
        self.declare_parameter("summary_json", "")
        p = lambda name: self.get_parameter(name).value  # noqa: E731

        self.status = StatusReporter(self, ROLE)
        self.leg_prefix, self.spacing_mm = self._session_info(str(p("session")), str(p("leg")))
        try:
            folds = tuple(f if f == "all" else int(f) for f in str(p("folds")).split(",") if f) or None
        except ValueError:
            raise ValueError("parameter folds must be comma-separated fold numbers or 'all', "
                             f"got {p('folds')!r}") from None
        predictor = declare_config(self, PredictorConfig, values={"folds": folds})
        self.method, self.segmenter = self._load_method(
            str(p("method")), str(p("model")) or os.environ.get("FLUO_SEGMENT_MODEL", ""), predictor)
        self.queue_size = max(1, int(p("queue_size")))
        self.isolate = bool(p("isolate"))
        self.marker_wait_s = float(p("marker_wait_s"))
        self.worker_index, self.worker_count = int(p("worker_index")), max(1, int(p("worker_count")))
        if not 0 <= self.worker_index < self.worker_count:
            raise ValueError(f"worker_index must be in 0..{self.worker_count - 1}, got {self.worker_index}")

        self._lock = threading.Condition()  # markers and calibration, shared with the worker
        self._markers: dict[int, dict[str, np.ndarray]] = {}
        self._intrinsics = None
        self._T_cam_from_mocap = None
        self._stop = threading.Event()
        self.counts = {"received": 0, "skipped_other_worker": 0, "segmented": 0, "published": 0,
                       "dropped": 0, "failed": 0, "isolated": 0, "not_isolated": 0, "isolation_failed": 0}
        self.ms: list[float] = []

        self._mask_pub = self.create_publisher(Image, "/segment/mask", qos_for("/segment/mask"))
        # flow control (issue 4, replay graph): the sync releases up to ~25 frames at once after its clock
        # lock, and --fast bursts; a depth-10 reader queue loses the oldest silently. Depth is not matched.
        # the reader holds what the worker queue may (a burst waits in one or the other, never lost between)
        self.create_subscription(Image, "/sync/image", self._on_image,
                                 deep_qos("/sync/image", max(64, self.queue_size)))
        self.create_subscription(MarkerArray, "/sync/markers", self._on_markers, deep_qos("/sync/markers", 64))
        self.create_subscription(TransformStamped, "/calib/camera", self._on_camera, qos_for("/calib/camera"))
        self.create_subscription(CameraInfo, "/calib/camera_info", self._on_camera_info,
                                 qos_for("/calib/camera_info"))
        # slow work off the executor: the shared drop-oldest queue (fluo_common.ros.work_queue)
        on_drop, on_error = counting_reporters(self.status, self.counts, self._lock, "segmentation")
        self._frames_seen = 0  # every /sync/image message, for the --fast backpressure report
        self._queue = WorkQueue(self._work, maxsize=self.queue_size, name="segmentation-worker",
                                identify=lambda f: -1 if f.index is None else f.index,
                                on_drop=on_drop, on_error=on_error, on_finished=self._report_frames)

    def _report_frames(self) -> None:
        """Frames finished with (segmented, failed, dropped, another worker's) on /fluo/progress: the
        MoCap replay of ``fluo run --fast`` holds back while too many wait here (issue 15)."""
        with self._lock:
            seen = self._frames_seen
        outstanding = self._queue.outstanding()
        report_frames(self, seen - outstanding, outstanding)

    # ------------------------------------------------------------ set-up helpers
    def _session_info(self, session: str, leg: str) -> tuple[str, tuple[float, float] | None]:
        prefix, spacing = None, None
        if session:
            from fluo_common.session import load_session

            s = load_session(session)
            prefix, spacing = s.leg_prefix, tuple(s.pixel_spacing_mm)
        if leg:
            if leg not in ("left", "right"):
                raise ValueError(f"parameter leg must be 'left' or 'right', got {leg!r}")
            prefix = "L" if leg == "left" else "R"
        if prefix is None:
            self.status.warn("no session and no leg parameter: target-leg isolation is off")
        return prefix, spacing

    def _load_method(self, method: str, model: str, predictor: PredictorConfig):
        if method not in ("auto", "nnunet", "baseline"):
            raise ValueError(f"parameter method must be auto, nnunet or baseline; got {method!r}")
        if method == "baseline" or (method == "auto" and not model):
            if method == "auto":
                self.status.warn("no nnU-Net model given (parameter model): using the CLASSICAL BASELINE")
            return "baseline", None
        if not model:
            raise ValueError("parameter model (an nnU-Net model folder) is required with method:=nnunet")
        from fluo_segment.predict import FemurSegmenter

        seg = FemurSegmenter(Path(model), predictor)
        self.get_logger().info(f"nnU-Net model {seg.model_dir} loaded in {seg.load_s:.1f} s")
        return "nnunet", seg

    # ------------------------------------------------------------ callbacks (convert, enqueue)
    def _on_image(self, msg: Image) -> None:
        with self._lock:
            self._frames_seen += 1
        try:
            image, stamp_ns, index = msg_to_image(msg)
        except ValueError as exc:
            self.counts["failed"] += 1
            self.status.error(f"/sync/image not decodable: {exc}")
            self._report_frames()
            return
        frame = msg.header.frame_id.partition("#")[0] or "xray_detector"
        with self._lock:
            self.counts["received"] += 1
            if index is not None and index % self.worker_count != self.worker_index:
                self.counts["skipped_other_worker"] += 1
                skip = True
            else:
                skip = False
        if skip:
            self._report_frames()
            return
        self._queue.put(_Frame(image, stamp_ns, index, frame))
        self._report_frames()  # at once: a --fast replay must see a burst arrive, not only its end

    def _on_markers(self, msg: MarkerArray) -> None:
        try:
            markers, _, index = msg_to_markers(msg)
        except ValueError as exc:
            self.status.warn(f"/sync/markers not usable: {exc}")
            return
        if index is None:
            return
        with self._lock:
            self._markers[index] = markers
            while len(self._markers) > MARKER_SETS_KEPT:  # bounded: oldest index out
                self._markers.pop(min(self._markers))
            self._lock.notify_all()

    def _on_camera(self, msg: TransformStamped) -> None:
        try:
            T_cam_from_mocap, _ = camera_from_msg(msg)
        except ValueError as exc:
            self.status.error(f"/calib/camera ignored: {exc}")
            return
        with self._lock:
            self._T_cam_from_mocap = T_cam_from_mocap

    def _on_camera_info(self, msg: CameraInfo) -> None:
        intr = camera_info_to_intrinsics(msg)
        with self._lock:
            self._intrinsics = intr

    # ------------------------------------------------------------ worker
    def _knee(self, index: int | None, shape) -> tuple[np.ndarray | None, np.ndarray | None]:
        if not self.isolate or self.leg_prefix is None or index is None:
            return None, None
        deadline = time.monotonic() + self.marker_wait_s
        with self._lock:
            while index not in self._markers and not self._stop.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._lock.wait(left)
            markers = self._markers.get(index)
            intr, T = self._intrinsics, self._T_cam_from_mocap
        if markers is None or intr is None or T is None:
            return None, None
        from fluo_segment.isolate import knee_and_thigh_uv

        if (intr.height_px, intr.width_px) != tuple(shape):
            intr = intr.scaled(shape[1] / intr.width_px)
        return knee_and_thigh_uv(markers, self.leg_prefix, intr, T)

    def _segment(self, image: np.ndarray, index: int | None) -> np.ndarray:
        from fluo_segment.isolate import isolate_target

        knee, thigh = self._knee(index, image.shape)
        if self.method == "baseline":
            from fluo_segment.baseline import classical_baseline_segment

            mask = classical_baseline_segment(image, knee_uv=knee, thigh_uv=thigh)
        else:
            mask = self.segmenter.predict(image, spacing_mm=self.spacing_mm)
            if knee is not None:
                res = isolate_target(mask, knee, thigh_uv=thigh)
                if res.ok:
                    mask = res.mask
                else:
                    self.counts["isolation_failed"] += 1
                    self.status.warn(f"frame {index}: target femur not isolated ({res.reason}); mask kept whole")
        self.counts["isolated" if knee is not None else "not_isolated"] += 1
        return mask

    def _work(self, item: _Frame) -> None:
        """Segment one frame and publish its mask (on the queue's worker thread; an exception is
        counted and reported by the queue, :meth:`_on_failed`)."""
        t0 = time.perf_counter()
        mask = self._segment(item.image, item.index)
        ms = (time.perf_counter() - t0) * 1000.0
        self.ms.append(ms)
        self.counts["segmented"] += 1
        out = image_to_msg(mask.astype(np.uint8) * MASK_VALUE, item.stamp_ns, frame=item.frame, index=item.index)
        try:
            self._mask_pub.publish(out)
            self.counts["published"] += 1
        except Exception as exc:  # context shut down at exit
            self.status.error(f"frame {item.index}: publish failed: {exc}")
        for k, v in self.counts.items():
            self.status.set(k, v)
        self.status.set("ms_per_frame", round(float(np.mean(self.ms[-50:])), 1))

    # ------------------------------------------------------------ runner API
    def pending(self) -> int:
        """Frames received but not yet segmented (queued)."""
        return self._queue.pending()

    def idle(self) -> bool:
        """No frame waits and none is in work (the runner waits for this before it ends a run)."""
        return self._queue.idle()

    def summary(self) -> dict:
        q = self._queue.stats
        with self._lock:
            return {
                "method": self.method,
                "model": None if self.segmenter is None else str(self.segmenter.model_dir),
                **self.counts,
                "dropped_indices": list(q.dropped_ids),
                "max_queue": q.max_depth,
                "queue_size": self.queue_size,
                "busy_s": round(q.busy_s, 3),
                "ms_per_frame": float(np.mean(self.ms)) if self.ms else None,
            }

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()  # a worker waiting for markers gives up
        self._queue.stop(timeout_s=5.0)
        path = str(self.get_parameter("summary_json").value)
        if path:  # fluo run --processes collects it
            Path(path).write_text(json.dumps(self.summary(), indent=2, default=float))


def main(args=None):
    return run_node(SegmentationNode, args)


if __name__ == "__main__":
    sys.exit(main())
