"""Sync: pairs every fluoroscopy image with its exposure pulse; ``/sync/image`` + ``/sync/markers``.

    python -m fluo_mocap_bringup.nodes.sync_node --ros-args -p use_sim_time:=true
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image, TimeReference
from visualization_msgs.msg import Marker, MarkerArray

from fluo_common.constants import NS_PER_MS, NS_PER_S
from fluo_common.frames import MOCAP, XRAY_DETECTOR, join_frame_id, split_frame_id
from fluo_common.markers import DEFAULT_MAX_GAP_NS
from fluo_common.ros.messages import (
    image_cdr_header,
    image_cdr_restamp,
    markers_from_cdr,
    markers_to_cdr,
    ns_to_time,
    time_to_ns,
)
from fluo_common.ros.node_main import run_node
from fluo_common.ros.params import declare_config
from fluo_common.ros.qos import IMAGE_BURST_DEPTH, deep_qos
from fluo_common.ros.raw_publish import RawPublisher
from fluo_common.ros.raw_take import RawReader
from fluo_common.ros.ready import PeerWait, announce_endpoints, ready_peers_of
from fluo_common.ros.status import StatusReporter
from fluo_mocap_bringup.ros.progress import ProgressChannel, drain, parse_counts, parse_roles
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
    tolerance_fraction, lock_images, lock_extra_pulses, max_pending_images, max_drift_ppm,
    drift_prior_ppm, sigma_factor, min_tolerance_ns
        Every field of :class:`fluo_mocap_bringup.sync.SyncConfig` but ``frame_period_ns``, same
        name, type and default (declared from the dataclass by
        :func:`fluo_common.ros.params.declare_config`).
    session : string
        Accepted (the runner passes it to every node); unused.
    frame_period_ms : double, 0.0
        Nominal frame period (``SyncConfig.frame_period_ns`` in ms); 0 = estimated from the image stamps.
    max_gap_ms : double, 30.0 (:data:`fluo_common.markers.DEFAULT_MAX_GAP_NS`)
        Markers are never interpolated across an occlusion longer than this.
    inputs : string, "mocap_replay,fluoro_replay"
        Roles whose end ends the input streams.
    end_grace_s : double, 2.0
    progress_step_ms : double, 0.0
        Report progress on ``/fluo/progress`` only when it advanced this much (lighter ``--fast`` runs).
    resume_counts : string, ""
        A restarted sync (``fluo run --processes``, :mod:`fluo_mocap_bringup.ros.runner.supervise`):
        ``/fluoro/exposure:P,/fluoro/image:I,/mocap/markers:M``, what the replays had published before it
        (counted by the runner; in ``--fast`` the replays wait while no sync is up). The counts of what it
        receives start there, so the fluoroscopy replay's watermarks (cumulative counts) stay true. It
        locks the clock anew on the images it receives; what its predecessor held is lost and the
        runner names those frames.
    resume_clock_ns : int, -1
        With ``resume_counts``: the last ``/clock`` the runner saw; the sync's progress starts there
        before its first MoCap frame (the ``--fast`` MoCap replay waits for that progress).
    restart_settle_s : double, 1.0
        While a node of the graph is being restarted (``restarting`` on ``/fluo/progress``, said by the
        ``--processes`` runner), pairs are held back, and for this long after its successor said ``ready``
        (its readers need that to match our writers): the successor gets them, not nobody. The end of the
        streams does not release them: the sync says ``done`` once they are out (a successor that never comes
        ends the run in the runner, which names the frames lost).
    summary_json : string, ""
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("frame_period_ms", 0.0)
        self.declare_parameter("max_gap_ms", DEFAULT_MAX_GAP_NS / NS_PER_MS)
        self.declare_parameter("inputs", "mocap_replay,fluoro_replay")
        self.declare_parameter("end_grace_s", 2.0)
        self.declare_parameter("progress_step_ms", 0.0)
        self.declare_parameter("restart_settle_s", 1.0)
        self.declare_parameter("resume_counts", "")
        self.declare_parameter("resume_clock_ns", -1)
        self.declare_parameter("summary_json", "")
        p = self.get_parameter
        self.resumed_from = parse_counts(p("resume_counts").value)
        clock_ns = int(p("resume_clock_ns").value)
        self._resume_ns = clock_ns if self.resumed_from and clock_ns >= 0 else None
        period_ms = float(p("frame_period_ms").value)
        # every pairing default lives in SyncConfig (the node once declared lock_images 8 /
        # max_pending_images 32 beside the dataclass's 16 / 64)
        self.config = declare_config(self, SyncConfig, values={
            "frame_period_ns": round(period_ms * NS_PER_MS) if period_ms > 0 else None})
        self.inputs = parse_roles(p("inputs").value)
        self.end_grace_s = float(p("end_grace_s").value)
        self.progress_step_ns = round(float(p("progress_step_ms").value) * NS_PER_MS)
        self._reported_ns: int | None = None
        self.summary_path = p("summary_json").value
        self.core = PulseImageSynchronizer(self.config)
        self.markers = MarkerBuffer(max_gap_ns=round(float(p("max_gap_ms").value) * NS_PER_MS))

        self._pending: deque[Paired] = deque()  # paired, waiting for markers after the exposure
        self._watermarks: deque[tuple[int | None, int | None, int]] = deque()  # (pulses, images announced, t_ns)
        self._fluoro_ns: int | None = None  # the fluoroscopy replay's progress, applied
        self.pairs: list[tuple[int, int, int]] = []
        self.unpaired_images: list[int] = []
        self.unpaired_pulses: list[int] = []
        self.received = {t: self.resumed_from.get(t, 0)
                         for t in ("/fluoro/image", "/fluoro/exposure", "/mocap/markers")}
        self.published = {"/sync/image": 0, "/sync/markers": 0}
        self.bad_messages = 0
        # a restarted replay resumes where the runner saw its predecessor stop; a message that reached us
        # and not the runner comes again: taken once, counted here (never paired twice)
        self._seen_pulses: set[int] = set()
        self._seen_images: set[int] = set()
        self.duplicates = {"/fluoro/exposure": 0, "/fluoro/image": 0}
        self.out_wall_ns: dict[int, int] = {}  # acquisition index -> wall time of /sync/image publish
        self.finished = False
        self._inputs_done_wall: float | None = None
        self._markers_ended = False
        self.restart_settle_s = float(p("restart_settle_s").value)
        self._restarting: set[str] = set()  # roles the runner is restarting: pairs wait for their successor
        self._release_at: float | None = None
        self.held_for_restart_s = 0.0
        self._held_since: float | None = None

        # the fluoroscopy reader's thread and the executor's callbacks take turns (RawReader); held until
        # the end of __init__, so no callback runs on a half-built node
        self._lock = threading.RLock()
        self._lock.acquire()
        # writer histories as deep as the image reader's: a reliable KEEP_LAST writer drops what a slow reader
        # (another process) has not acknowledged once its history is full; with the contract's 10, a
        # --fast --processes --record run at full resolution lost 1-2 /sync/markers to the runner's process
        # (its recorder busy with the images) in 1 of 17 runs
        self._image_pub = RawPublisher(self.create_publisher(Image, "/sync/image",
                                                            deep_qos("/sync/image", IMAGE_BURST_DEPTH)))
        self._markers_pub = self.create_publisher(MarkerArray, "/sync/markers",
                                                  deep_qos("/sync/markers", IMAGE_BURST_DEPTH))
        self.status = StatusReporter(self, ROLE)
        # pulses and images on a reader thread of their own (RawReader), pulses first: an image is
        # handled only once the pulses queued before it are in. Images raw, taken with their 3 MB copies
        # made without the GIL, and re-stamped in their CDR bytes (no deserialise + serialise)
        self._fluoro_reader = RawReader(self, [
            (TimeReference, "/fluoro/exposure", deep_qos("/fluoro/exposure", 100), self._on_pulse, False),
            (Image, "/fluoro/image", deep_qos("/fluoro/image", IMAGE_BURST_DEPTH), self._on_image, True),
        ], lock=self._lock, on_error=self._reader_failed)
        subs = {
            **self._fluoro_reader.subscriptions,
            # raw: the CDR is parsed directly (markers_from_cdr), ~15x cheaper than deserialising
            "/mocap/markers": self.create_subscription(MarkerArray, "/mocap/markers", self._locked(self._on_markers),
                                                       deep_qos("/mocap/markers", 300), raw=True),
        }
        # "ready" once the readers of the inputs in the graph have matched their writers
        need = (["/mocap/markers"] if "mocap_replay" in self.inputs else []) + (
            ["/fluoro/exposure", "/fluoro/image"] if "fluoro_replay" in self.inputs else [])
        self._wait_match = [subs[t] for t in need]
        self._subs = subs
        self.progress = ProgressChannel(self, ROLE, callback=self._locked(self._on_progress))
        # fluo run --processes: "ready" once matched to every other node of the run (fluo_common.ros.ready)
        helpers = self._fluoro_reader.helpers
        announce_endpoints(self, ROLE, also=helpers)
        self._peer_wait = PeerWait(self, ready_peers_of(self, ROLE), also=helpers)
        self._ready = False
        self.create_timer(0.05, self._locked(self._tick), clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._lock.release()

    # ------------------------------------------------------------ callbacks
    def _locked(self, fn):
        """``fn`` holding the node's lock (the image reader thread calls in too)."""
        def call(*args):
            with self._lock:
                return fn(*args)
        return call

    def _reader_failed(self, exc: Exception) -> None:
        self.bad_messages += 1
        self.status.error(f"fluoroscopy reader: {exc.__class__.__name__}: {exc}")

    def _held(self) -> bool:
        """Pairs wait: a node is restarting, or its successor said ``ready`` less than ``restart_settle_s``
        ago (also after the end of the streams: :meth:`finish` waits for them)."""
        held = bool(self._restarting) or (self._release_at is not None and time.monotonic() < self._release_at)
        now = time.monotonic()
        if held and self._held_since is None:
            self._held_since = now
        elif not held and self._held_since is not None:
            self.held_for_restart_s += now - self._held_since
            self._held_since = None
        return held

    def _tick(self) -> None:
        if self._pending and (self._restarting or self._release_at is not None) and not self._held():
            self._release_at = None
            self._emit()
        if not self._ready and all(sub.get_publisher_count() > 0 for sub in self._wait_match) \
                and self._peer_wait.done():
            self._ready = True
            self.progress.publish("ready")
            # a report made before "ready" (a restarted sync hears the replays' last reports at once) is
            # overwritten by it: say it again, or a --fast replay waiting for our progress never moves
            self._reported_ns = None
            self._report_progress()
        self._check_end()

    def _on_pulse(self, msg: TimeReference) -> None:
        try:
            _, index = split_frame_id(msg.source)
        except ValueError:
            index = None
        if index is not None and index in self._seen_pulses:
            self.duplicates["/fluoro/exposure"] += 1
            return
        self.received["/fluoro/exposure"] += 1
        if index is not None:
            self._seen_pulses.add(index)
        if index is None:
            self.bad_messages += 1
            self.status.warn(f"/fluoro/exposure without a pulse index in source ({msg.source!r})")
            index = 10**9 + self.received["/fluoro/exposure"]
        self._handle(self.core.add_pulse(index, time_to_ns(msg.header.stamp)))
        if self._watermarks:
            self._apply_watermarks()

    def _on_image(self, data: bytes) -> None:
        self.received["/fluoro/image"] += 1
        try:
            try:
                stamp_ns, frame_id, _ = image_cdr_header(data)
            except ValueError:  # not little-endian XCDR1 (another writer): through rclpy, once
                data = serialize_message(deserialize_message(data, Image))
                stamp_ns, frame_id, _ = image_cdr_header(data)
            _, index = split_frame_id(frame_id)
        except (ValueError, RuntimeError) as exc:
            self.bad_messages += 1
            self.status.error(f"/fluoro/image unreadable: {exc}: not paired")
            return
        if index is None:
            self.bad_messages += 1
            self.status.error(f"/fluoro/image without an acquisition index in frame_id "
                              f"({frame_id!r}): not paired")
            return
        if index in self._seen_images:
            self.duplicates["/fluoro/image"] += 1
            self.received["/fluoro/image"] -= 1  # counted on arrival above; a repeat is not news
            return
        self._seen_images.add(index)
        self._handle(self.core.add_image(index, stamp_ns, payload=data))
        if self._watermarks:
            self._apply_watermarks()

    def _on_markers(self, data: bytes) -> None:
        # this frame and those queued behind it (a --fast burst: one executor wake-up, not 100)
        for raw in (data, *drain(self._subs["/mocap/markers"], 32)):
            self.received["/mocap/markers"] += 1
            try:
                markers, stamp, _ = markers_from_cdr(raw)
            except ValueError as exc:
                self.bad_messages += 1
                self.status.warn(f"/mocap/markers: {exc}")
                continue
            if stamp is None:  # every marker occluded: the frame carries no stamp, nothing to add
                continue
            self.markers.add(stamp, markers)
            self._emit()
        self._report_progress()

    def _on_progress(self, role: str, peer) -> None:
        if peer.state == "restarting":
            self._restarting.add(role)
        elif role in self._restarting:
            self._restarting.discard(role)
            self._release_at = time.monotonic() + self.restart_settle_s
        if role == "fluoro_replay" and peer.t_ns is not None and not self.finished:
            # the fluoroscopy replay has published every pulse up to t_ns (the first n of them)
            self._watermarks.append((peer.counts.get("/fluoro/exposure"), peer.counts.get("/fluoro/image"),
                                     peer.t_ns))
            self._apply_watermarks()
        if role in self.inputs and self._inputs_done_wall is None and all(
            (self.progress.peer(r) is not None and self.progress.peer(r).state in ("done", "stopped"))
            for r in self.inputs
        ):
            self._inputs_done_wall = time.monotonic()
        self._check_end()

    def _apply_watermarks(self) -> None:
        """Advance the core to the fluoroscopy replay's progress once the pulses and images it announces
        are here.

        Progress and pulses travel on different topics, which DDS does not order against each other
        (asynchronous publishing, another process): a watermark that overtook its last pulse would
        make that pulse look late and its image unpaired. Images count too: the progress the sync
        reports (which paces the MoCap replay in ``--fast``) never runs ahead of images still queued
        for its image reader, so no more images are ever in flight than the credit window allows."""
        t = None
        while self._watermarks and all(n is None or self.received[topic] >= n for topic, n in zip(
                ("/fluoro/exposure", "/fluoro/image"), self._watermarks[0][:2], strict=False)):
            t = self._watermarks.popleft()[2]
        if t is not None and not self.finished:
            self._fluoro_ns = t
            self._handle(self.core.advance(t))
            self._report_progress()  # our progress may have waited for the fluoroscopy side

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
                self.status.warn(f"pulse {ev.pulse_index} at {ev.stamp_ns / NS_PER_S:.4f} s not paired: {ev.reason}")
        if events:
            st = self.core.stats()
            for key in ("clock_offset_ms", "clock_drift_ppm", "frame_period_ms", "ambiguous"):
                if st[key] is not None:
                    self.status.set(key, st[key])
        self._emit()

    def _emit(self) -> None:
        if self._pending and self._held():
            return
        while self._pending and (self._markers_ended or self.markers.covers(self._pending[0].exposure_ns)):
            ev = self._pending.popleft()
            img = image_cdr_restamp(ev.payload, ev.exposure_ns, join_frame_id(XRAY_DETECTOR, ev.image_index))
            at = self.markers.at(ev.exposure_ns)
            if any(np.all(np.isfinite(v)) for v in at.values()):
                mk = markers_to_cdr(at, ev.exposure_ns, frame=MOCAP, index=ev.image_index)
            else:
                mk = MarkerArray()
                m = Marker(action=Marker.DELETEALL)
                m.header.stamp = ns_to_time(ev.exposure_ns)
                m.header.frame_id = join_frame_id(MOCAP, ev.image_index)
                mk.markers.append(m)
            # the image first: its /sync/markers completes the pair (the runner follows /sync/markers to name
            # the frames a restarted sync lost; an image out without its markers counts as lost)
            self._image_pub.publish(img)
            self._markers_pub.publish(mk)
            self.out_wall_ns[ev.image_index] = time.time_ns()
            self.published["/sync/markers"] += 1
            self.published["/sync/image"] += 1

    def _progress_counts(self) -> dict[str, int]:
        """The ``/sync/image`` count of a progress report (consumers' backlogs are measured against it)."""
        return {"/sync/image": self.published["/sync/image"]}

    def _report_progress(self) -> None:
        if self.finished:
            return
        t = self.markers.latest_ns
        if t is None:
            t = self._resume_ns  # a restarted sync before its first MoCap frame
        f = self.progress.peer("fluoro_replay")
        if f is not None and t is not None and f.state not in ("done", "stopped"):
            if self._fluoro_ns is None:
                return  # nothing from the fluoroscopy side applied yet
            t = min(t, self._fluoro_ns)
        if t is not None and (self._reported_ns is None or t - self._reported_ns >= self.progress_step_ns):
            if self._reported_ns is None or t > self._reported_ns:
                self._reported_ns = t
                # with the /sync/image count: --fast backpressure measures the consumers' backlogs by it
                self.progress.publish("running", t, self._progress_counts())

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
        if not self._markers_ended:
            self._markers_ended = True
            self._handle(self.core.finish())
        self._emit()
        if self._pending:
            # held for a node that is restarting (_held): called again by each tick until they are out. Before,
            # the end released them at once, to nobody: a successor that was up after the walk's last frame got
            # none of them (all 60 frames lost in one local run, the kill 2.1 s before the end of a 4 s walk)
            return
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
        with self._lock:
            return self._summary()

    def _summary(self) -> dict:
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
            "duplicates_ignored": dict(self.duplicates),
            "held_for_restart_s": round(self.held_for_restart_s, 3),
            "sync_publish_wall_ns": {str(k): v for k, v in self.out_wall_ns.items()},
            "resumed_from": dict(self.resumed_from) or None,
        }

    def close(self) -> None:
        self._fluoro_reader.close()
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2))


def main(args=None):
    return run_node(SyncNode, args)


if __name__ == "__main__":
    sys.exit(main())
