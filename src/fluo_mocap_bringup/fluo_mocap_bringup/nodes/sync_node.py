"""Sync: pairs every fluoroscopy image with its exposure pulse; ``/sync/image`` + ``/sync/markers``.

    python -m fluo_mocap_bringup.nodes.sync_node --ros-args -p use_sim_time:=true
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import Image, TimeReference
from visualization_msgs.msg import Marker, MarkerArray

from fluo_common.frames import MOCAP, XRAY_DETECTOR, join_frame_id, split_frame_id
from fluo_common.ros.messages import markers_to_msg, msg_to_markers, ns_to_time, time_to_ns
from fluo_common.ros.node_main import run_node
from fluo_common.ros.qos import qos_for
from fluo_common.ros.status import StatusReporter
from fluo_mocap_bringup.ros.progress import ProgressChannel, deep_qos, parse_roles
from fluo_mocap_bringup.sync import (
    MarkerBuffer,
    Paired,
    PulseImageSynchronizer,
    SyncConfig,
    UnpairedImage,
    UnpairedPulse,
)

__all__ = ["SyncNode", "main"]

ROLE = "sync"


class SyncNode(Node):
    """Pairs ``/fluoro/image`` with ``/fluoro/exposure`` (core: :mod:`fluo_mocap_bringup.sync`) and
    publishes the pair, both stamped with the exposure instant on the MoCap clock:

    * ``/sync/image``: the image, ``frame_id`` ``xray_detector#<acquisition index>``;
    * ``/sync/markers``: markers interpolated to the exposure instant, every Marker's ``frame_id``
      ``mocap#<acquisition index>`` (a set with no visible marker is one DELETEALL marker carrying the
      header, so the index is never lost).

    Unpaired images and pulses are reported on ``/fluo/status`` and in :meth:`summary`, by index.
    The streams end when the roles in ``inputs`` report done on ``/fluo/progress`` and what they
    announced has arrived (or ``end_grace_s`` later).

    Parameters
    ----------
    session : string
        Accepted (the runner passes it to every node); unused.
    tolerance_fraction : double, 0.3
        Pairing tolerance as a fraction of the frame period.
    frame_period_ms : double, 0.0
        Nominal frame period; 0 = estimated from the image stamps.
    lock_images : int, 8
    max_pending_images : int, 32
        Bounded look-ahead (images waiting for a decision).
    max_gap_ms : double, 30.0
        Markers are never interpolated across an occlusion longer than this.
    inputs : string, "mocap_replay,fluoro_replay"
        Roles whose end ends the input streams.
    end_grace_s : double, 2.0
    progress_step_ms : double, 0.0
        Report progress on ``/fluo/progress`` only when it advanced this much (lighter ``--fast`` runs).
    summary_json : string, ""
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("tolerance_fraction", 0.3)
        self.declare_parameter("frame_period_ms", 0.0)
        self.declare_parameter("lock_images", 8)
        self.declare_parameter("max_pending_images", 32)
        self.declare_parameter("max_gap_ms", 30.0)
        self.declare_parameter("inputs", "mocap_replay,fluoro_replay")
        self.declare_parameter("end_grace_s", 2.0)
        self.declare_parameter("progress_step_ms", 0.0)
        self.declare_parameter("summary_json", "")
        p = self.get_parameter
        period_ms = float(p("frame_period_ms").value)
        self.config = SyncConfig(
            frame_period_ns=int(period_ms * 1e6) if period_ms > 0 else None,
            tolerance_fraction=float(p("tolerance_fraction").value),
            lock_images=int(p("lock_images").value),
            max_pending_images=int(p("max_pending_images").value),
        )
        self.inputs = parse_roles(p("inputs").value)
        self.end_grace_s = float(p("end_grace_s").value)
        self.progress_step_ns = int(float(p("progress_step_ms").value) * 1e6)
        self._reported_ns: int | None = None
        self.summary_path = p("summary_json").value
        self.core = PulseImageSynchronizer(self.config)
        self.markers = MarkerBuffer(max_gap_ns=int(float(p("max_gap_ms").value) * 1e6))

        self._pending: deque[Paired] = deque()  # paired, waiting for markers after the exposure
        self.pairs: list[tuple[int, int, int]] = []
        self.unpaired_images: list[int] = []
        self.unpaired_pulses: list[int] = []
        self.received = {"/fluoro/image": 0, "/fluoro/exposure": 0, "/mocap/markers": 0}
        self.published = {"/sync/image": 0, "/sync/markers": 0}
        self.bad_messages = 0
        self.out_wall_ns: dict[int, int] = {}  # acquisition index -> wall time of /sync/image publish
        self.finished = False
        self._inputs_done_wall: float | None = None
        self._markers_ended = False

        self._image_pub = self.create_publisher(Image, "/sync/image", qos_for("/sync/image"))
        self._markers_pub = self.create_publisher(MarkerArray, "/sync/markers", qos_for("/sync/markers"))
        self.status = StatusReporter(self, ROLE)
        # pulses subscribed before progress: when both are ready the executor takes pulses first
        subs = {
            "/fluoro/exposure": self.create_subscription(TimeReference, "/fluoro/exposure", self._on_pulse,
                                                         deep_qos("/fluoro/exposure", 100)),
            "/fluoro/image": self.create_subscription(Image, "/fluoro/image", self._on_image,
                                                      deep_qos("/fluoro/image", 30)),
            "/mocap/markers": self.create_subscription(MarkerArray, "/mocap/markers", self._on_markers,
                                                       deep_qos("/mocap/markers", 300)),
        }
        # "ready" once the readers of the inputs in the graph have matched their writers
        need = (["/mocap/markers"] if "mocap_replay" in self.inputs else []) + (
            ["/fluoro/exposure", "/fluoro/image"] if "fluoro_replay" in self.inputs else [])
        self._wait_match = [subs[t] for t in need]
        self.progress = ProgressChannel(self, ROLE, callback=self._on_progress)
        self._ready = False
        self.create_timer(0.05, self._tick, clock=Clock(clock_type=ClockType.STEADY_TIME))

    # ------------------------------------------------------------ callbacks
    def _tick(self) -> None:
        if not self._ready and all(sub.get_publisher_count() > 0 for sub in self._wait_match):
            self._ready = True
            self.progress.publish("ready")
        self._check_end()

    def _on_pulse(self, msg: TimeReference) -> None:
        self.received["/fluoro/exposure"] += 1
        try:
            _, index = split_frame_id(msg.source)
        except ValueError:
            index = None
        if index is None:
            self.bad_messages += 1
            self.status.warn(f"/fluoro/exposure without a pulse index in source ({msg.source!r})")
            index = 10**9 + self.received["/fluoro/exposure"]
        self._handle(self.core.add_pulse(index, time_to_ns(msg.header.stamp)))

    def _on_image(self, msg: Image) -> None:
        self.received["/fluoro/image"] += 1
        try:
            _, index = split_frame_id(msg.header.frame_id)
        except ValueError:
            index = None
        if index is None:
            self.bad_messages += 1
            self.status.error(f"/fluoro/image without an acquisition index in frame_id "
                              f"({msg.header.frame_id!r}): not paired")
            return
        self._handle(self.core.add_image(index, time_to_ns(msg.header.stamp), payload=msg))

    def _on_markers(self, msg: MarkerArray) -> None:
        self.received["/mocap/markers"] += 1
        try:
            markers, stamp, _ = msg_to_markers(msg)
        except ValueError as exc:
            self.bad_messages += 1
            self.status.warn(f"/mocap/markers: {exc}")
            return
        if stamp is None:  # every marker occluded: the frame carries no stamp, nothing to add
            return
        self.markers.add(stamp, markers)
        self._emit()
        self._report_progress()

    def _on_progress(self, role: str, peer) -> None:
        if role == "fluoro_replay" and peer.t_ns is not None and not self.finished:
            # the fluoroscopy replay has published every pulse up to t_ns
            self._handle(self.core.advance(peer.t_ns))
            self._report_progress()  # our progress may have waited for the fluoroscopy side
        if role in self.inputs and self._inputs_done_wall is None and all(
            (self.progress.peer(r) is not None and self.progress.peer(r).state in ("done", "stopped"))
            for r in self.inputs
        ):
            self._inputs_done_wall = time.monotonic()
        self._check_end()

    # ------------------------------------------------------------ core events -> topics
    def _handle(self, events: list) -> None:
        for ev in events:
            if isinstance(ev, Paired):
                self.pairs.append((ev.image_index, ev.pulse_index, ev.exposure_ns))
                self._pending.append(ev)
                self.status.increment("pairs")
            elif isinstance(ev, UnpairedImage):
                self.unpaired_images.append(ev.image_index)
                self.status.increment("unpaired_images")
                self.status.warn(f"image {ev.image_index} not paired: {ev.reason}")
            elif isinstance(ev, UnpairedPulse):
                self.unpaired_pulses.append(ev.pulse_index)
                self.status.increment("unpaired_pulses")
                self.status.warn(f"pulse {ev.pulse_index} at {ev.stamp_ns / 1e9:.4f} s not paired: {ev.reason}")
        if events:
            st = self.core.stats()
            for key in ("clock_offset_ms", "clock_drift_ppm", "frame_period_ms", "ambiguous"):
                if st[key] is not None:
                    self.status.set(key, st[key])
        self._emit()

    def _emit(self) -> None:
        while self._pending and (self._markers_ended or self.markers.covers(self._pending[0].exposure_ns)):
            ev = self._pending.popleft()
            img: Image = ev.payload
            img.header.stamp = ns_to_time(ev.exposure_ns)
            img.header.frame_id = join_frame_id(XRAY_DETECTOR, ev.image_index)
            mk = markers_to_msg(self.markers.at(ev.exposure_ns), ev.exposure_ns, frame=MOCAP,
                                index=ev.image_index)
            if not mk.markers:
                m = Marker(action=Marker.DELETEALL)
                m.header.stamp = img.header.stamp
                m.header.frame_id = join_frame_id(MOCAP, ev.image_index)
                mk.markers.append(m)
            self._markers_pub.publish(mk)
            self._image_pub.publish(img)
            self.out_wall_ns[ev.image_index] = time.time_ns()
            self.published["/sync/markers"] += 1
            self.published["/sync/image"] += 1

    def _report_progress(self) -> None:
        if self.finished:
            return
        t = self.markers.latest_ns
        f = self.progress.peer("fluoro_replay")
        if f is not None and f.t_ns is not None and t is not None and f.state not in ("done", "stopped"):
            t = min(t, f.t_ns)
        if t is not None and (self._reported_ns is None or t - self._reported_ns >= self.progress_step_ns):
            if self._reported_ns is None or t > self._reported_ns:
                self._reported_ns = t
                self.progress.publish("running", t)

    def _check_end(self) -> None:
        if self.finished or self._inputs_done_wall is None:
            return
        announced_ok = True
        for role in self.inputs:
            peer = self.progress.peer(role)
            for topic, n in (peer.counts if peer else {}).items():
                if topic in self.received and self.received[topic] < n:
                    announced_ok = False
        if not announced_ok and time.monotonic() - self._inputs_done_wall < self.end_grace_s:
            return
        self.finish()

    def finish(self) -> None:
        """End of the input streams: decide everything, publish what is paired, report done."""
        if self.finished:
            return
        self._markers_ended = True
        self._handle(self.core.finish())
        self._emit()
        self.finished = True
        st = self.core.stats()
        if st["ambiguous"]:
            self.status.warn("pairing ambiguous: a clock one frame period off pairs as many images "
                             "(first pulse dropped?)")
        self.status.set("dropped", self.dropped())
        self.progress.publish("done", self.markers.latest_ns, dict(self.published))

    def dropped(self) -> int:
        """Messages announced by the inputs but never received."""
        lost = 0
        for role in self.inputs:
            peer = self.progress.peer(role)
            for topic, n in (peer.counts if peer else {}).items():
                if topic in self.received:
                    lost += max(0, n - self.received[topic])
        return lost

    def summary(self) -> dict:
        st = self.core.stats()
        return {
            "role": ROLE,
            "done": self.finished,
            "pairs": [list(p) for p in sorted(self.pairs)],
            "unpaired_images": sorted(self.unpaired_images),
            "unpaired_pulses": sorted(self.unpaired_pulses),
            "clock_offset_ms": st["clock_offset_ms"],
            "clock_drift_ppm": st["clock_drift_ppm"],
            "frame_period_ms": st["frame_period_ms"],
            "ambiguous": st["ambiguous"],
            "lock": st["lock"],
            "late_pulses": st["late_pulses"],
            "max_abs_residual_ms": st["max_abs_residual_ms"],
            "received": dict(self.received),
            "published": dict(self.published),
            "dropped": self.dropped(),
            "bad_messages": self.bad_messages,
            "sync_publish_wall_ns": {str(k): v for k, v in self.out_wall_ns.items()},
        }

    def close(self) -> None:
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2))


def main(args=None):
    return run_node(SyncNode, args)


if __name__ == "__main__":
    sys.exit(main())
