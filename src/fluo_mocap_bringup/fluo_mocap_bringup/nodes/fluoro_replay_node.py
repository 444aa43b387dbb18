"""Fluoroscopy replay: ``/fluoro/image``, ``/fluoro/exposure`` and the latched ``/fluoro/camera_info``.

    python -m fluo_mocap_bringup.nodes.fluoro_replay_node --ros-args -p session:=bags/sessions/walk
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, TimeReference

from fluo_common.camera import Intrinsics
from fluo_common.frames import MOCAP, XRAY_DETECTOR, join_frame_id
from fluo_common.io.c3d import read_c3d
from fluo_common.io.dicom import read_fluoro
from fluo_common.io.pulses import session_pulse_times
from fluo_common.ros.messages import (
    ImageCdr,
    image_to_cdr,
    intrinsics_to_camera_info,
    time_reference_to_msg,
    time_to_ns,
)
from fluo_common.ros.node_main import run_node
from fluo_common.ros.qos import IMAGE_BURST_DEPTH, deep_qos, qos_for
from fluo_common.ros.raw_publish import RawPublisher
from fluo_common.ros.ready import PeerWait, ready_peers_of
from fluo_common.ros.status import StatusReporter
from fluo_common.session import load_session
from fluo_mocap_bringup.replay import FluoroSchedule, due_until
from fluo_mocap_bringup.ros.progress import ProgressChannel, parse_counts

__all__ = ["FluoroReplayNode", "main"]

ROLE = "fluoro_replay"
CLOCK_ROLE = "mocap_replay"
END = 2**62  # "the clock has ended": everything is due


class FluoroReplayNode(Node):
    """Replays a session's fluoroscopy and its exposure pulses, driven by ``/clock``.

    * ``/fluoro/image``: frames in acquisition order, stamped on the fluoroscope clock, ``frame_id``
      ``xray_detector#<acquisition index>``; sent when the simulated clock passes the image's schedule
      time (first image at the first pulse + ``image_latency_ms``, then the fluoroscope's spacing).
    * ``/fluoro/exposure``: one TimeReference per exposure of the session's pulse source (the pulses
      detected in its pulse channel, or the times of its ``files.pulses``), stamped on the MoCap clock,
      ``source`` = ``pulse#<index in the pulse list>``.
    * ``/fluoro/camera_info`` (latched): nominal intrinsics from the session's SID and pixel spacing.

    A missing pulse channel, a bad pulse file or dropped frames are reported (``/fluo/status``, summary);
    the images keep flowing. When the MoCap replay reports done, everything not yet sent goes out.

    Parameters
    ----------
    session : str
    image_latency_ms : double, 0.0
        Read-out delay between an exposure and its image's arrival.
    prefetch : int, 4
        Images decoded ahead (a worker thread decodes, neither the executor nor the publisher does).
    progress_every : int, 1
        Report progress on ``/fluo/progress`` at most every n clock ticks unless something was sent.
        The reported ``t_ns`` looks ahead: nothing is published before the next scheduled pulse or
        image, so it is the instant just before that one (a report per sent batch suffices).
    resume_counts : string, ""
        A restarted replay (``fluo run --processes``, :mod:`fluo_mocap_bringup.ros.runner.supervise`):
        ``/fluoro/exposure:P,/fluoro/image:I``, what its dead predecessor had published. The replay
        starts at pulse ``P`` and image ``I`` (positions in the pulse list and the series), counts from
        there, and skips the images before ``I`` without decoding them.
    resume_clock_ns : int, -1
        With ``resume_counts``: the last ``/clock`` the runner saw, taken as the current instant at once
        (in ``--fast`` the clock source may be waiting for this replay and tick no more before it reports).
    summary_json : string, ""
    """

    def __init__(self, **kwargs):
        super().__init__(ROLE, **kwargs)
        self.declare_parameter("session", "")
        self.declare_parameter("image_latency_ms", 0.0)
        self.declare_parameter("prefetch", 4)
        self.declare_parameter("progress_every", 1)
        self.declare_parameter("resume_counts", "")
        self.declare_parameter("resume_clock_ns", -1)
        self.declare_parameter("summary_json", "")
        p = self.get_parameter
        self.resumed_from = parse_counts(p("resume_counts").value)
        resume_clock_ns = int(p("resume_clock_ns").value)
        self.session_path = p("session").value
        if not self.session_path:
            raise ValueError("fluoro_replay: parameter 'session' (the session folder) is required")
        latency_ns = int(float(p("image_latency_ms").value) * 1e6)
        self.prefetch = max(1, int(p("prefetch").value))
        self.progress_every = max(1, int(p("progress_every").value))
        self.summary_path = p("summary_json").value

        self.status = StatusReporter(self, ROLE)
        session = load_session(self.session_path)
        # frames decode lazily, on the worker thread; a corrupt file is left out and said (its pulse goes
        # unpaired, the rest replays)
        self.series = read_fluoro(session.fluoro_path, skip_unreadable=True)
        self.problems: list[str] = []
        for message in self.series.skipped:
            self._problem("error", f"frame skipped: {message}")
        self.skipped_files = list(self.series.skipped)
        trial = read_c3d(session.c3d_path)
        try:
            pulses = session_pulse_times(session, trial)
        except (KeyError, ValueError) as exc:
            pulses = np.zeros(0, dtype=np.int64)
            self._problem("error", f"no exposure pulses: {str(exc).strip(chr(39))}")
        t0 = trial.frame_times_ns()
        self.schedule = FluoroSchedule.build(pulses, self.series.frame_times_ns,
                                             fallback_anchor_ns=int(t0[0]) if t0.size else 0,
                                             latency_ns=latency_ns)
        self.missing_indices = [int(i) for i in self.series.missing_indices]
        if self.missing_indices:
            self._problem("warn", f"{len(self.missing_indices)} fluoroscopy frames missing from the "
                          f"acquisition (indices {self.missing_indices}) in {self.series.source}")
        sp = session.pixel_spacing_mm
        self.intrinsics = Intrinsics.from_sid(sid_mm=session.sid_mm, pixel_spacing_mm=sp,
                                              width_px=self.series.columns, height_px=self.series.rows)

        # deeper writer queues than the contract's 10 (depth is not matched): the images of a --fast
        # burst stay until a slow reader (another process) has them
        # RawPublisher: one copy of the serialised frame, made with the GIL released
        self._image_pub = RawPublisher(self.create_publisher(Image, "/fluoro/image",
                                                            deep_qos("/fluoro/image", IMAGE_BURST_DEPTH)))
        self._pulse_pub = self.create_publisher(TimeReference, "/fluoro/exposure", deep_qos("/fluoro/exposure", 100))
        self._info_pub = self.create_publisher(CameraInfo, "/fluoro/camera_info", qos_for("/fluoro/camera_info"))
        self._info_pub.publish(intrinsics_to_camera_info(self.intrinsics, int(t0[0]) if t0.size else 0,
                                                         frame=XRAY_DETECTOR))
        self.published = {"/fluoro/image": self.resumed_from.get("/fluoro/image", 0),
                          "/fluoro/exposure": self.resumed_from.get("/fluoro/exposure", 0),
                          "/fluoro/camera_info": 1}
        for topic, n in (("/fluoro/image", self.series.n_frames), ("/fluoro/exposure", pulses.size)):
            if self.published[topic] > n:
                raise ValueError(f"fluoro_replay: parameter 'resume_counts' resumes {topic} at "
                                 f"{self.published[topic]}, but the session has {n}")
        self.publish_wall_ns: dict[int, int] = {}  # acquisition index -> wall time of publish (latency)
        self._cond = threading.Condition()
        self._now_ns: int | None = resume_clock_ns if self.resumed_from and resume_clock_ns >= 0 else None
        self._clock_done = False
        self._stop = threading.Event()
        self.done = False
        self.progress = ProgressChannel(self, ROLE, callback=self._on_progress)
        self._clock_sub = self.create_subscription(Clock, "/clock", self._on_clock, qos_for("/clock"))
        self.status.set("frames", int(self.series.n_frames))
        self.status.set("pulses", int(pulses.size))
        self._decoder = ThreadPoolExecutor(1, thread_name_prefix="fluoro-decode")
        # fluo run --processes: "ready" once matched to every other node of the run (fluo_common.ros.ready)
        self._peer_wait = PeerWait(self, ready_peers_of(self, ROLE))
        self._thread = threading.Thread(target=self._run, name="fluoro_replay", daemon=True)
        self._thread.start()

    def _problem(self, level: str, message: str) -> None:
        self.problems.append(message)
        (self.status.error if level == "error" else self.status.warn)(message)

    # ------------------------------------------------------------ callbacks: convert and hand over
    def _on_clock(self, msg: Clock) -> None:
        t = time_to_ns(msg.clock)
        with self._cond:
            if self._now_ns is None or t > self._now_ns:
                self._now_ns = t
                self._cond.notify_all()

    def _wake(self, _future=None) -> None:
        with self._cond:
            self._cond.notify_all()

    def _on_progress(self, role: str, peer) -> None:
        if role == CLOCK_ROLE and peer.state in ("done", "stopped"):
            with self._cond:
                self._clock_done = True
                self._cond.notify_all()

    # ------------------------------------------------------------ worker: decode, publish when due
    def _run(self) -> None:
        try:
            self._publish_loop()
        except Exception as exc:
            self._problem("error", f"replay failed: {exc.__class__.__name__}: {exc}")
        finally:
            self.done = not self._stop.is_set()
            counts = dict(self.published)
            self.progress.publish("done" if self.done else "stopped", self._now_ns, counts)

    def _publish_loop(self) -> None:
        # "ready" once /clock is matched (its source publishes nothing before every role is ready)
        while not self._stop.is_set() and self._clock_sub.get_publisher_count() == 0:
            time.sleep(0.02)
        self._peer_wait.wait(stop=self._stop)
        self.progress.publish("ready")
        pulses = self.schedule.pulse_times_ns
        send = self.schedule.image_send_ns
        acq = self.series.acquisition_indices
        stamps = self.series.frame_times_ns
        # serialised Images, decoded ahead on a worker thread: each frame is read from its file straight
        # into the message bytes (ImageCdr; one copy), file reads and numpy release the GIL, so decoding
        # overlaps the rest of the graph. Signed or 32-bit data are refused by image_to_cdr's checks.
        making: deque[ImageCdr] = deque()
        shape = (self.series.rows, self.series.columns)
        direct = self.series.dtype in (np.dtype(np.uint8), np.dtype(np.uint16))

        def into(k: int) -> np.ndarray:
            making.append(ImageCdr(shape, self.series.dtype, int(stamps[k]), frame=XRAY_DETECTOR, index=int(acq[k])))
            return making[-1].pixels

        jp = self.published["/fluoro/exposure"]  # 0, or where a restarted replay resumes
        ji = decoded = self.published["/fluoro/image"]
        frames = self.series.iter_frames(out=into if direct else None, start=ji)
        ready: deque[Future] = deque()
        last_now: int | None = None
        ticks = 0
        reported = -1

        def encode(k: int) -> bytes:
            if not direct:
                return image_to_cdr(next(frames), int(stamps[k]), frame=XRAY_DETECTOR, index=int(acq[k]))
            next(frames)
            return making.popleft().data()

        while True:
            while decoded < send.size and len(ready) < self.prefetch and not self._stop.is_set():
                fut = self._decoder.submit(encode, decoded)  # one worker: frames stay in order
                fut.add_done_callback(self._wake)
                ready.append(fut)
                decoded += 1
            with self._cond:
                while not self._stop.is_set():
                    now = END if self._clock_done else self._now_ns
                    if now is not None and now != last_now:
                        head_due = ji < send.size and send[ji] <= now
                        if not head_due or (ready and ready[0].done()):
                            break  # the clock moved: publish what is due and report progress
                    self._cond.wait(0.1)
                if self._stop.is_set():
                    return
            if now is None or now == last_now:
                continue
            jp_end = due_until(pulses, jp, now)
            ji_end = due_until(send, ji, now)
            sent_any = jp_end > jp or ji_end > ji
            # publish in MoCap-clock order: pulses and images interleaved by time
            while jp < jp_end or ji < ji_end:
                if ji < ji_end and (jp >= jp_end or send[ji] < pulses[jp]):
                    if not ready or not ready[0].done():
                        # still decoding this one: what lies before it is out (a long tick in
                        # --fast holds many images; report as it goes, so the replay keeps moving)
                        nxt = int(send[ji]) if jp >= jp_end else min(int(send[ji]), int(pulses[jp]))
                        if nxt - 1 > reported:
                            reported = nxt - 1
                            self._report(reported)
                        break
                    self._image_pub.publish(ready.popleft().result())
                    self.publish_wall_ns[int(acq[ji])] = time.time_ns()
                    self.published["/fluoro/image"] += 1
                    ji += 1
                else:
                    m = time_reference_to_msg(int(pulses[jp]), source=join_frame_id("pulse", jp),
                                              frame=MOCAP)
                    self._pulse_pub.publish(m)
                    self.published["/fluoro/exposure"] += 1
                    jp += 1
            if jp >= jp_end and ji >= ji_end:  # everything due is out
                last_now = now
                ticks += 1
                # nothing else is published before the next scheduled pulse or image, so the
                # progress may promise up to just before it: the sync decides an image as soon as
                # its pulse is out, and ticks without news need no report
                nxt = min(int(pulses[jp]) if jp < pulses.size else END, int(send[ji]) if ji < send.size else END)
                mark = min(max(now, nxt - 1), END - 1)
                if now < END and mark > reported and (sent_any or ticks % self.progress_every == 0
                                                      or reported < 0):
                    reported = mark
                    self._report(mark)
            if jp >= pulses.size and ji >= send.size:
                return

    def _report(self, t_ns: int) -> None:
        # with the pulse and image counts: topics are not ordered against each other, so the sync uses
        # t_ns only once it holds that many of each
        self.progress.publish("running", t_ns, {"/fluoro/exposure": self.published["/fluoro/exposure"],
                                                "/fluoro/image": self.published["/fluoro/image"]})

    # ------------------------------------------------------------ reporting
    def summary(self) -> dict:
        return {
            "role": ROLE,
            "done": self.done,
            "published": dict(self.published),
            "frames": int(self.series.n_frames),
            "pulses": int(self.schedule.pulse_times_ns.size),
            "missing_frames": list(self.missing_indices),
            "problems": list(self.problems),
            "skipped_files": list(self.skipped_files),
            "image_publish_wall_ns": {str(k): v for k, v in self.publish_wall_ns.items()},
            "resumed_from": dict(self.resumed_from) or None,
        }

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._decoder.shutdown(wait=True, cancel_futures=True)
        if self.summary_path:
            Path(self.summary_path).write_text(json.dumps(self.summary(), indent=2))


def main(args=None):
    return run_node(FluoroReplayNode, args)


if __name__ == "__main__":
    sys.exit(main())
