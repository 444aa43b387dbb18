"""Registration of a stream of frames: joining each image with its initial pose (and mask), start poses,
tracking, bookkeeping (the ROS-free core of the registration node).

A frame is ready when its image, its initial pose (``/init/pose``), the calibrated intrinsics and, for
the ``sm`` metric, its segmentation mask have all arrived, matched by acquisition index. The start
pose is the initial pose (``start="init"``) or, with ``start="tracking"``, the previous registered
frame's pose moved by the MoCap motion between the two exposures
(:func:`fluo_register.optimise.tracking_start`) when that frame registered with quality "good" or
"check" and is at most ``tracking_max_gap`` indices back; else the initial pose.

Nothing is dropped silently: every frame that never became ready is listed at the end with what it
was waiting for (:meth:`RegisterStream.summary`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from fluo_common.camera import Intrinsics
from fluo_common.transforms import Pose6, RigidTransform
from fluo_register.metrics import parse_metric
from fluo_register.optimise import RegisterConfig, Registrar, RegistrationResult, tracking_start
from fluo_register.render import RenderModel

__all__ = ["STARTS", "TRACKING_DEPTHS", "FrameJob", "RegisterStream", "StreamConfig"]

#: Start-pose strategies.
STARTS = ("init", "tracking")
#: Where a tracking start takes its depth from (:attr:`StreamConfig.tracking_depth`).
TRACKING_DEPTHS = ("init", "registered")


@dataclass(frozen=True)
class StreamConfig:
    """How the stream chooses start poses.

    Attributes
    ----------
    start : {"init", "tracking"}
        ``tracking`` needs one worker (the previous frame's result): with several workers sharing a
        stream each must start from the initial pose, so the split does not change results.
    tracking_max_gap : int
        Largest index gap bridged by tracking.
    tracking_depth : {"init", "registered"}
        Where a tracking start takes its depth from: the current initial pose (along the viewing ray of
        the model's rotation centre, :func:`fluo_register.optimise.tracking_start`) or the previous
        registered pose, as the rest of the start.
    keep : int
        Frames kept waiting for their missing parts before the oldest is reported as never ready.
    """

    start: str = "init"
    tracking_max_gap: int = 2
    tracking_depth: str = "init"
    keep: int = 256

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}; got {self.start!r}")
        if self.tracking_depth not in TRACKING_DEPTHS:
            raise ValueError(f"tracking_depth must be one of {', '.join(TRACKING_DEPTHS)}; got {self.tracking_depth!r}")
        if self.tracking_max_gap < 1 or self.keep < 1:
            raise ValueError("tracking_max_gap and keep must be >= 1")


@dataclass
class FrameJob:
    """One frame's inputs, gathered by acquisition index."""

    index: int
    stamp_ns: int | None = None
    image: np.ndarray | None = None
    frame_id: str = "xray_detector"
    T_init: RigidTransform | None = None
    mask: np.ndarray | None = None

    def missing(self, need_mask: bool, intrinsics: Intrinsics | None) -> list[str]:
        out = []
        if self.image is None:
            out.append("image (/sync/image)")
        if self.T_init is None:
            out.append("initial pose (/init/pose)")
        if need_mask and self.mask is None:
            out.append("mask (/segment/mask)")
        if intrinsics is None:
            out.append("calibrated intrinsics (/calib/camera_info)")
        return out


@dataclass
class _Done:
    index: int
    result: RegistrationResult
    T_init: RigidTransform
    start: str


class RegisterStream:
    """Joins inputs by index and registers ready frames (call :meth:`run` on a worker thread).

    Parameters
    ----------
    model : RenderModel
    config : RegisterConfig
    stream : StreamConfig
    """

    def __init__(self, model: RenderModel, config: RegisterConfig, stream: StreamConfig = StreamConfig(), *,
                 T_bone_from_model: RigidTransform | None = None):
        self.model = model
        self.T_bone_from_model = T_bone_from_model or RigidTransform.identity("bone", "bone")
        self.config = config
        self.stream = stream
        self.intrinsics: Intrinsics | None = None
        self._registrar: Registrar | None = None
        self._jobs: dict[int, FrameJob] = {}
        self._done: dict[int, _Done] = {}
        self.never_ready: list[dict] = []
        self.need_mask = "sm" in parse_metric(config.metric)

    # ------------------------------------------------------------ inputs (return ready jobs)
    def set_intrinsics(self, K: Intrinsics) -> list[FrameJob]:
        if self.intrinsics != K:
            self.intrinsics = K
            self._registrar = None
        return self._ready()

    def _job(self, index: int) -> FrameJob:
        job = self._jobs.get(index)
        if job is None:
            job = self._jobs[index] = FrameJob(index)
            while len(self._jobs) > self.stream.keep:
                old = min(self._jobs)
                j = self._jobs.pop(old)
                self.never_ready.append({"index": old, "waiting_for": j.missing(self.need_mask, self.intrinsics)})
        return job

    def add_image(self, index: int, stamp_ns: int, image: np.ndarray, frame_id: str = "xray_detector"
                  ) -> list[FrameJob]:
        j = self._job(index)
        j.stamp_ns, j.image, j.frame_id = stamp_ns, image, frame_id
        return self._ready(index)

    def add_init(self, index: int, T_cam_from_bone: RigidTransform) -> list[FrameJob]:
        self._job(index).T_init = T_cam_from_bone
        return self._ready(index)

    def add_mask(self, index: int, mask: np.ndarray) -> list[FrameJob]:
        self._job(index).mask = np.asarray(mask) > 0
        return self._ready(index)

    def _ready(self, index: int | None = None) -> list[FrameJob]:
        keys = list(self._jobs) if index is None else [index]
        out = []
        for k in sorted(keys):
            j = self._jobs.get(k)
            if j is not None and not j.missing(self.need_mask, self.intrinsics):
                out.append(self._jobs.pop(k))
        return out

    # ------------------------------------------------------------ work
    def registrar_for(self, shape: tuple[int, int]) -> Registrar:
        K = self.intrinsics
        if K is None:
            raise ValueError("no calibrated intrinsics yet")
        if (K.height_px, K.width_px) != tuple(shape):
            K = K.scaled(shape[1] / K.width_px)
            if (K.height_px, K.width_px) != tuple(shape):
                raise ValueError(f"image is {shape[1]}x{shape[0]} px; the calibrated camera "
                                 f"{self.intrinsics.width_px}x{self.intrinsics.height_px} does not scale to it")
        if self._registrar is None or self._registrar.intrinsics != K:
            self._registrar = Registrar(self.model, K, self.config)
        return self._registrar

    def start_for(self, job: FrameJob) -> tuple[RigidTransform, str]:
        """The start pose of ``job`` and which strategy gave it."""
        if self.stream.start == "tracking":
            prev = [k for k in self._done if job.index - self.stream.tracking_max_gap <= k < job.index]
            if prev:
                d = self._done[max(prev)]
                if d.result.ok and d.result.quality in ("good", "check"):
                    at = (self.T_bone_from_model.apply(self.model.centre_mm)
                          if self.stream.tracking_depth == "init" else None)
                    return tracking_start(d.result.T_cam_from_bone, d.T_init, job.T_init,
                                          depth_from_init_at_mm=at), "tracking"
        return job.T_init, "init"

    def run(self, job: FrameJob) -> tuple[RegistrationResult, str]:
        """Register one ready frame; returns the result (poses in ``files.bone``'s frame) and the start
        strategy used."""
        reg = self.registrar_for(job.image.shape)
        T0, how = self.start_for(job)
        res = reg.register(job.image, T0 @ self.T_bone_from_model, mask=job.mask)
        if res.ok:
            T = res.T_cam_from_bone @ self.T_bone_from_model.inverse()
            res = replace(res, T_cam_from_bone=T, pose6=Pose6.from_T_cam_from_bone(T), T_start=T0)
        self._done[job.index] = _Done(job.index, res, job.T_init, how)
        while len(self._done) > 8:  # tracking needs only the last few
            self._done.pop(min(self._done))
        return res, how

    def waiting(self) -> list[dict]:
        """Frames still waiting for a part, with what they wait for."""
        return [{"index": k, "waiting_for": j.missing(self.need_mask, self.intrinsics)}
                for k, j in sorted(self._jobs.items())]


@dataclass
class StreamTally:
    """Counts and per-frame records for the node's summary."""

    registered: int = 0
    failed: int = 0
    quality: dict = field(default_factory=lambda: {"good": 0, "check": 0, "poor": 0, "failed": 0})
    seconds: list = field(default_factory=list)
    evals: list = field(default_factory=list)
    frames: list = field(default_factory=list)

    def add(self, index: int, res: RegistrationResult, how: str) -> None:
        self.quality[res.quality] = self.quality.get(res.quality, 0) + 1
        if res.ok:
            self.registered += 1
            self.seconds.append(res.time_s)
            self.evals.append(res.n_evals)
        else:
            self.failed += 1
        self.frames.append({"index": index, "ok": res.ok, "reason": res.reason, "start": how,
                            "quality": res.quality, "score": res.score, "n_evals": res.n_evals,
                            "time_s": round(res.time_s, 3), "on_bound": list(res.on_bound)})

    def summary(self) -> dict:
        return {"registered": self.registered, "failed": self.failed, "quality": dict(self.quality),
                "s_per_frame": float(np.mean(self.seconds)) if self.seconds else None,
                "evals_per_frame": float(np.mean(self.evals)) if self.evals else None,
                "frames": self.frames}
