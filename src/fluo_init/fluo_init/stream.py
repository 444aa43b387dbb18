"""The initializer's per-frame logic for a stream of synced frames (what the node runs, ROS-free).

Order of operations for one synced frame (acquisition index ``i``, exposure stamp ``t``)::

    markers -> Initializer.estimate (cube fit, camera chain) -> raw T_cam_from_bone
            -> bias correction (when enabled and registered frames exist)
            -> causal smoothing (when enabled) -> published /init/pose for frame i

* No camera yet (``/calib/camera`` is latched but may arrive after the first frames): frames wait in
  a bounded queue (``pending_max``); overflow drops the oldest and counts it (``dropped_no_camera``).
* Missing markers: the frame is refused with the labels named; nothing is guessed or published.
* ``/register/pose`` for frame ``i`` pairs with the *raw* initial pose of frame ``i`` (kept for the
  last ``keep_raw`` frames) and updates the bias estimate for the following frames.
"""

from __future__ import annotations

from collections import Counter, OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from fluo_common.frames import CAM, MOCAP
from fluo_common.transforms import RigidTransform
from fluo_init.bias import BIAS_MODES, DepthBiasCorrector
from fluo_init.pose import Initializer
from fluo_init.smoothing import ExponentialPoseSmoother

__all__ = ["FrameOutput", "InitStream", "StreamConfig"]


@dataclass(frozen=True)
class FrameOutput:
    """The initializer's answer for one synced frame.

    Attributes
    ----------
    index : int or None
        Acquisition index of the fluoroscopy frame.
    stamp_ns : int or None
        Exposure instant on the MoCap clock.
    ok : bool
    T_cam_from_bone : RigidTransform or None
        What to publish (bias-corrected and smoothed when enabled).
    reason : str
        Why the frame was refused.
    missing : tuple of str
    """

    index: int | None
    stamp_ns: int | None
    ok: bool
    T_cam_from_bone: RigidTransform | None = None
    reason: str = ""
    missing: tuple[str, ...] = ()


@dataclass(frozen=True)
class StreamConfig:
    """Settings of :class:`InitStream` (the initializer node declares them as its ROS parameters).

    Attributes
    ----------
    bias_mode : {"off", "camera", "rigid", "depth"}
        Depth-bias correction from registered poses (:mod:`fluo_init.bias`, thesis 3.2.2), measured at
        the epicondyle midpoint of the bone cube. The default ``depth`` corrects only the depth (camera
        y) and does nothing until ``/register/pose`` pairs arrive.
    bias_max_pairs : int, optional
        Pairs the bias estimate keeps (None = all); with ``bias_keep="first"`` the first ones.
    bias_keep : {"first", "last"}
    smoothing_time_constant_s : float
        Causal pose smoothing time constant in s; 0 = off.
    pending_max : int
        Frames kept while waiting for the camera (oldest dropped and counted beyond).
    keep_raw : int
        Raw initial poses kept for pairing with registrations.
    """

    bias_mode: str = "depth"
    bias_max_pairs: int | None = None
    bias_keep: str = "last"
    smoothing_time_constant_s: float = 0.0
    pending_max: int = 30
    keep_raw: int = 300

    def __post_init__(self):
        if self.bias_mode not in ("off", *BIAS_MODES):
            raise ValueError(f"bias_mode must be one of off, {', '.join(BIAS_MODES)}; got {self.bias_mode!r}")
        if self.pending_max < 0 or self.keep_raw < 1:
            raise ValueError(f"pending_max must be >= 0 and keep_raw >= 1, got {self.pending_max}, {self.keep_raw}")
        if self.bias_max_pairs is not None and self.bias_max_pairs < 1:
            raise ValueError(f"bias_max_pairs must be >= 1 (or unset for all), got {self.bias_max_pairs}")
        if self.smoothing_time_constant_s < 0:
            raise ValueError(f"smoothing_time_constant_s must be >= 0, got {self.smoothing_time_constant_s}")


class InitStream:
    """Per-frame state of the initializer (module docstring).

    Parameters
    ----------
    initializer : Initializer
    config : StreamConfig
    """

    def __init__(self, initializer: Initializer, config: StreamConfig | None = None):
        config = StreamConfig() if config is None else config
        self.config = config
        self.initializer = initializer
        self.bias = None if config.bias_mode == "off" else DepthBiasCorrector(
            mode=config.bias_mode, max_pairs=config.bias_max_pairs, keep=config.bias_keep,
            pivot_mm=initializer.bone.cube.epicondyle_midpoint_mm)  # the offset at the knee (fluo_init.bias)
        self.smoother = ExponentialPoseSmoother(time_constant_s=config.smoothing_time_constant_s)
        self.T_cam_from_mocap: RigidTransform | None = None
        self._pending: deque[tuple[int | None, int | None, dict]] = deque()
        self.pending_max = int(config.pending_max)
        self._raw: OrderedDict[int, RigidTransform] = OrderedDict()
        self.keep_raw = int(config.keep_raw)
        self.counts: Counter[str] = Counter()
        self.missing_counts: Counter[str] = Counter()
        self.refused: dict[int, str] = {}  # acquisition index -> why it got no pose

    # ---------------------------------------------------------------- inputs
    def set_camera(self, T_cam_from_mocap: RigidTransform) -> list[FrameOutput]:
        """New camera pose (from ``/calib/camera`` via :func:`fluo_common.ros.messages.camera_from_msg`);
        returns the frames that were waiting for it, processed."""
        if (T_cam_from_mocap.to_frame, T_cam_from_mocap.from_frame) != (CAM, MOCAP):
            raise ValueError(f"the camera pose must be T_cam_from_mocap, got {T_cam_from_mocap.name}")
        self.T_cam_from_mocap = T_cam_from_mocap
        self.counts["camera_updates"] += 1
        waiting = list(self._pending)
        self._pending.clear()
        return [self._process(i, t, m) for i, t, m in waiting]

    def add_markers(self, index: int | None, stamp_ns: int | None,
                    markers_mm: dict[str, np.ndarray]) -> FrameOutput | None:
        """One synced marker set; None while it waits for the camera."""
        self.counts["frames_in"] += 1
        if self.T_cam_from_mocap is None:
            if self.pending_max == 0:
                self.counts["dropped_no_camera"] += 1
                self._refuse(index, "no camera pose (/calib/camera) yet")
                return FrameOutput(index, stamp_ns, False, reason="no camera pose (/calib/camera) yet")
            if len(self._pending) >= self.pending_max:
                old = self._pending.popleft()
                self.counts["dropped_no_camera"] += 1
                self._refuse(old[0], f"no camera pose (/calib/camera) while {self.pending_max} frames waited")
            self._pending.append((index, stamp_ns, markers_mm))
            return None
        return self._process(index, stamp_ns, markers_mm)

    def add_registered(self, index: int | None, T_cam_from_bone: RigidTransform) -> bool:
        """A registered pose; True when it updated the bias estimate."""
        self.counts["registered_in"] += 1
        if self.bias is None or index is None:
            return False
        raw = self._raw.get(int(index))
        if raw is None:
            self.counts["registered_unpaired"] += 1
            return False
        used = self.bias.add_pair(raw, T_cam_from_bone.relabel(to_frame=raw.to_frame, from_frame=raw.from_frame))
        if used:
            self.counts["bias_pairs"] += 1
        return used

    def refuse(self, index: int | None, reason: str) -> FrameOutput:
        """A synced frame refused before the cube fit (no marker visible at all: not counted in ``frames_in``),
        named with ``reason``."""
        self.counts["refused"] += 1
        self._refuse(index, reason)
        return FrameOutput(index, None, False, reason=reason)

    def refuse_pending(self, reason: str = "no camera pose (/calib/camera) by the end of the run") -> int:
        """At the end: the frames still waiting for the camera are refused with ``reason`` (never left
        without an answer); returns how many."""
        n = len(self._pending)
        for index, _, _ in self._pending:
            self.counts["dropped_no_camera"] += 1
            self._refuse(index, reason)
        self._pending.clear()
        return n

    @property
    def pending(self) -> int:
        return len(self._pending)

    def _refuse(self, index: int | None, reason: str) -> None:
        if index is not None:
            self.refused[int(index)] = reason

    # ---------------------------------------------------------------- work
    def _process(self, index, stamp_ns, markers_mm) -> FrameOutput:
        res = self.initializer.estimate(markers_mm, self.T_cam_from_mocap)
        if not res.ok:
            self.counts["refused"] += 1
            self.missing_counts.update(res.missing)
            self._refuse(index, res.reason)
            where = f"frame {index}" if index is not None else "frame (no index)"
            return FrameOutput(index, stamp_ns, False, reason=f"{where}: refused, {res.reason}",
                               missing=res.missing)
        T = res.T_cam_from_bone
        if index is not None:
            self._raw[int(index)] = T
            while len(self._raw) > self.keep_raw:
                self._raw.popitem(last=False)
        if self.bias is not None:
            T = self.bias.correct(T)
        if stamp_ns is not None:
            T = self.smoother.update(int(stamp_ns), T)
        self.counts["published"] += 1
        return FrameOutput(index, stamp_ns, True, T)

    def summary(self) -> dict:
        est = None if self.bias is None else self.bias.estimate
        return {
            "counts": dict(self.counts),
            "missing_markers": dict(self.missing_counts),
            "pending": self.pending,
            # the frames without a pose and why (fluo run does not count them as lost; the frames that got
            # neither a pose nor a reason are, fluo_mocap_bringup.ros.runner.summary.add_unanswered)
            "answered_frames": {str(k): v for k, v in sorted(self.refused.items())},
            "camera": self.T_cam_from_mocap is not None,
            "bias_offset_cam_mm": None if est is None else [float(v) for v in est.offset_cam_mm],
            "bias_pairs": 0 if est is None else est.n_pairs,
        }
