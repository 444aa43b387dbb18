"""Registration of a stream of frames: joining each image with its initial pose (and mask), start poses,
tracking, bookkeeping (the ROS-free core of the registration node).

A frame is ready when its image, its initial pose (``/init/pose``), the calibrated intrinsics and, for
the ``sm`` metric, its segmentation mask have all arrived, matched by acquisition index. The start
pose is the initial pose (``start="init"``) or, with ``start="tracking"``, a registered frame's pose
moved by the MoCap motion between the two exposures (:func:`fluo_register.optimise.tracking_start`):
of the last ``tracking_window`` frames that registered with quality "good" or "check", the newest at
most ``tracking_max_gap`` indices back, the medoid of their starts
(:func:`fluo_register.optimise.consensus_tracking_start`, :func:`tracking_history`); with none (the
first frames, and after a gap or a run of poor results), the initial pose, corrected as below once it
can be (``tracking_fallback="corrected"``, the default) or as it is (``"init"``).

With ``start="corrected"`` the start is the initial pose corrected by the systematic offset between the
earlier frames' initial poses and their registrations flagged "good" (:func:`corrected_start`,
:data:`CORRECTION`: the rigid bone-frame offset of :mod:`fluo_init.bias`, its component-wise median), once
at least ``CORRECTION["min_pairs"]`` of them are in; the realistic phantom's initial poses share a 5-9 deg
rotation error that a search from the raw pose has to undo every frame (docs/registration.md,
"Bias-corrected MoCap starts").

Motion smear (docs/registration.md, "Motion smear"). With an exposure time (``exposure_ms`` > 0), a
complete frame k is held until frame k+1's initial pose arrives, so that the bone's image velocity is
the central difference of the neighbouring initial poses (:func:`fluo_register.optimise.exposure_smear_px`,
the same estimate as ``fluo eval register --exposure-ms``). It is released one-sided (backward) as soon as
an initial pose of a later frame arrives instead (the initializer publishes in index order, so k+1 will
not come), or ``smear_wait_s`` after it became complete with the worker idle (the last frame of a
stream; while the worker is busy the wait starts again, see :meth:`RegisterStream.tick`). Each frame's record
says which difference it got (``smear``: central, backward, forward or none) and the smear in px.

Nothing is dropped silently: every frame that never became ready is listed at the end with what it
was waiting for (:meth:`RegisterStream.summary`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import Pose6, RigidTransform
from fluo_init.bias import estimate_bias
from fluo_register.metrics import MetricConfig, parse_metric
from fluo_register.optimise import (
    RegisterConfig,
    Registrar,
    RegistrationResult,
    consensus_tracking_start,
    exposure_smear_px,
)
from fluo_register.render import RenderModel

__all__ = ["CORRECTION", "STARTS", "TRACKING_DEPTHS", "TRACKING_FALLBACKS", "FrameJob", "RegisterStream",
           "StreamConfig", "corrected_start", "frame_metric_config", "tracking_history", "young_track_config"]

#: Start-pose strategies.
STARTS = ("init", "tracking", "corrected")
#: The correction of initial poses by registered ones (``start="corrected"``, and ``fluo eval register``'s
#: ``mocap_corrected`` / ``mocap_online``; :mod:`fluo_init.bias`): its model and average, the quality flags
#: of the results it learns from, and the fewest of them it corrects with (fewer: the initial pose as is).
CORRECTION = {"mode": "rigid", "average": "median", "quality": ("good",), "min_pairs": 3}
#: Where a tracking start takes its depth from (:attr:`StreamConfig.tracking_depth`).
TRACKING_DEPTHS = ("init", "registered")
#: What a tracking frame without a usable history starts from (:attr:`StreamConfig.tracking_fallback`).
TRACKING_FALLBACKS = ("corrected", "init")


@dataclass(frozen=True)
class StreamConfig:
    """How the stream chooses start poses.

    Attributes
    ----------
    start : {"init", "tracking", "corrected"}
        ``tracking`` and ``corrected`` need one worker (the earlier frames' results): with several workers
        sharing a stream each must start from the initial pose, so the split does not change results.
    tracking_max_gap : int
        Largest index gap bridged by tracking.
    tracking_window : int
        How many of the last registered frames a tracking start is made from
        (:func:`fluo_register.optimise.consensus_tracking_start`, :func:`tracking_history`): each gives a
        candidate start, and the medoid of three or more wins, so that one frame that registered astray
        without being flagged is outvoted. 1: the previous frame alone.
    tracking_depth : {"init", "registered"}
        Where a tracking start takes its depth from: the current initial pose (along the viewing ray of
        the model's rotation centre, :func:`fluo_register.optimise.tracking_start`) or the previous
        registered pose, as the rest of the start.
    tracking_fallback : {"corrected", "init"}
        What a tracking frame without a usable history starts from: its initial pose corrected by the
        earlier frames' good results (:func:`corrected_start`, once there are enough; the default), or its
        initial pose as it is. Measured (every frame of seeds 5, 8, 11, 12, GC, 6 ms exposure, one run each):
        74 of 95 frames with the correction, 68 without (docs/registration.md, "Bias-corrected MoCap starts").
    young_kick_deg : float
        With ``start="tracking"``: a frame whose start rests on fewer than ``tracking_window`` registered
        frames (the first of a track, and the next ones until the window is full) is registered with tilt
        kicks of this angle, each searching the coarse stage (:attr:`RegisterConfig.tilt_kick_deg`,
        ``tilt_kick_search="coarse"``; :func:`young_track_config`): a track begins from an initial pose
        and carries what its first frames find, so those search wider. 0: no kicks. Frames tracked from
        a full window are registered as configured.
    keep : int
        Frames kept waiting for their missing parts before the oldest is reported as never ready.
    exposure_ms : float
        The fluoroscope's exposure (pulse) time, ms: each frame's renderings are smeared by the bone's
        image motion during it (module docstring). 0: no smear. Negative (the default): from the
        fluoroscopy's DICOM header (ExposureTimeInuS or ExposureTime), given to :class:`RegisterStream`
        as ``exposure_ms`` by whoever reads it (the registration node); no smear when the header has none.
    smear_wait_s : float
        With a smear, how long (s, wall clock) a complete frame waits for the next frame's initial pose,
        once the worker has nothing else in hand (:meth:`RegisterStream.tick`), before it is registered
        with a one-sided difference.
    """

    start: str = "init"
    tracking_max_gap: int = 2
    tracking_window: int = 3
    tracking_depth: str = "init"
    tracking_fallback: str = "corrected"
    young_kick_deg: float = 5.0
    keep: int = 256
    exposure_ms: float = -1.0
    smear_wait_s: float = 1.0

    def __post_init__(self) -> None:
        if self.start not in STARTS:
            raise ValueError(f"start must be one of {', '.join(STARTS)}; got {self.start!r}")
        if self.tracking_fallback not in TRACKING_FALLBACKS:
            raise ValueError(f"tracking_fallback must be one of {', '.join(TRACKING_FALLBACKS)}; "
                             f"got {self.tracking_fallback!r}")
        if self.tracking_depth not in TRACKING_DEPTHS:
            raise ValueError(f"tracking_depth must be one of {', '.join(TRACKING_DEPTHS)}; got {self.tracking_depth!r}")
        if self.tracking_max_gap < 1 or self.keep < 1 or self.tracking_window < 1:
            raise ValueError("tracking_max_gap, tracking_window and keep must be >= 1")
        if not (np.isfinite(self.young_kick_deg) and 0.0 <= self.young_kick_deg <= 30.0):
            raise ValueError(f"young_kick_deg must be in [0, 30] degrees, got {self.young_kick_deg}")
        if not np.isfinite(self.exposure_ms) or not self.smear_wait_s >= 0:
            raise ValueError("exposure_ms must be finite and smear_wait_s >= 0")

    @property
    def corrects_initial_pose(self) -> bool:
        """Whether a frame may start from its corrected initial pose (:func:`corrected_start`): always with
        ``start="corrected"``, and tracking's frames without a usable history with
        ``tracking_fallback="corrected"``."""
        return self.start == "corrected" or (self.start == "tracking" and self.tracking_fallback == "corrected")


def frame_metric_config(pixel_mm: float, calibrated: Intrinsics, frame: Intrinsics) -> MetricConfig:
    """The metric's settings for a frame: :meth:`MetricConfig.for_pixel_mm` of the detector pixel
    ``pixel_mm`` (mm, at the calibrated size ``calibrated``), scaled to the frame's size (``frame``, the
    calibrated intrinsics scaled to it): a frame at half the size has pixels twice as large."""
    return MetricConfig.for_pixel_mm(float(pixel_mm) * calibrated.width_px / frame.width_px)


def corrected_start(pairs: dict[int, tuple], index: int, T_init: RigidTransform) -> tuple[RigidTransform, int]:
    """Frame ``index``'s initial pose corrected by the systematic offset between other frames' initial and
    registered poses (:data:`CORRECTION`; module docstring). Beyond the thesis, whose MoCap-based poses
    were off by a systematic offset too (3.2.2): here it is measured from the registrations themselves.

    Parameters
    ----------
    pairs : dict
        ``{acquisition index: (T_init, T_registered, quality)}`` of frames registered so far (the stream:
        earlier frames; ``fluo eval register``'s ``mocap_corrected``: a first pass over every frame), every
        ``T_cam_from_bone`` in the same frames.
    index : int
        The frame to start; its own pair, if any, is left out.
    T_init : RigidTransform
        Its initial pose.

    Returns
    -------
    (RigidTransform, int)
        The start, and how many pairs gave the correction (below ``min_pairs``: ``T_init`` unchanged).
    """
    pairs_used = [(ini, reg) for j, (ini, reg, q) in sorted(pairs.items())
                  if j != index and q in CORRECTION["quality"]]
    if len(pairs_used) < CORRECTION["min_pairs"]:
        return T_init, len(pairs_used)
    est = estimate_bias([p[0] for p in pairs_used], [p[1] for p in pairs_used], mode=CORRECTION["mode"],
                        average=CORRECTION["average"])
    return est.apply(T_init), len(pairs_used)


def young_track_config(config: RegisterConfig, stream: StreamConfig, n_history: int) -> RegisterConfig:
    """The registration settings of a frame whose start rests on ``n_history`` registered frames
    (:attr:`StreamConfig.young_kick_deg`): ``config`` with coarse tilt kicks for a young tracking frame,
    ``config`` itself otherwise (also when it has kicks of its own)."""
    if (stream.start != "tracking" or stream.young_kick_deg <= 0 or n_history >= stream.tracking_window
            or config.tilt_kick_deg > 0):
        return config
    return replace(config, tilt_kick_deg=stream.young_kick_deg, tilt_kick_search="coarse")


def tracking_history(done: dict[int, tuple[RigidTransform, RegistrationResult]], index: int, max_gap: int,
                     window: int) -> list[tuple[RigidTransform, RigidTransform]]:
    """The registered frames a tracking start for frame ``index`` is made from.

    Parameters
    ----------
    done : dict
        Acquisition index -> (initial pose, registration result) of the frames registered so far.
    index : int
        The frame to start.
    max_gap, window : int
        :attr:`StreamConfig.tracking_max_gap`, :attr:`StreamConfig.tracking_window`.

    Returns
    -------
    list of (T_init, T_registered)
        Oldest first: the newest ``window`` frames before ``index`` that registered with quality "good"
        or "check", none more than ``max_gap + window - 1`` indices back; empty (start from the initial
        pose) when the newest of them is more than ``max_gap`` back.
    """
    usable = sorted(k for k, (_, r) in done.items()
                    if index - max_gap - (window - 1) <= k < index and r.ok and r.quality in ("good", "check"))
    if not usable or usable[-1] < index - max_gap:
        return []
    return [(done[k][0], done[k][1].T_cam_from_bone) for k in usable[-window:]]


@dataclass
class FrameJob:
    """One frame's inputs, gathered by acquisition index."""

    index: int
    stamp_ns: int | None = None
    image: np.ndarray | None = None
    frame_id: str = "xray_detector"
    T_init: RigidTransform | None = None
    mask: np.ndarray | None = None
    smear_px: tuple[float, float] | None = None
    smear: str = "off"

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


#: What a held frame waits for (:meth:`RegisterStream.waiting`).
_HELD_FOR = "next frame's initial pose (for the motion smear)"


class RegisterStream:
    """Joins inputs by index and registers ready frames (call :meth:`run` on a worker thread).

    Parameters
    ----------
    model : RenderModel
    config : RegisterConfig
    stream : StreamConfig
    T_bone_from_model : RigidTransform, optional
        The render model's frame in ``files.bone``'s frame (:func:`fluo_register.model.session_model`).
    exposure_ms : float, optional
        The exposure time read from the fluoroscopy (DICOM header), used when ``stream.exposure_ms`` is
        negative ("from the fluoroscopy"); None there: no smear.
    clock : callable, optional
        Seconds, monotonic (``time.monotonic``); for :attr:`StreamConfig.smear_wait_s`.
    pixel_mm : float, optional
        The frames' detector pixel size, mm, at the calibrated image size (the session's
        ``pixel_spacing_mm``): the metric's lengths in pixels follow it (:meth:`MetricConfig.for_pixel_mm`;
        a frame of another size than the calibration's scales it). None: the defaults (1.28 mm pixels).
    """

    def __init__(self, model: RenderModel, config: RegisterConfig, stream: StreamConfig = StreamConfig(), *,
                 T_bone_from_model: RigidTransform | None = None, exposure_ms: float | None = None,
                 clock: Callable[[], float] = time.monotonic, pixel_mm: float | None = None):
        if pixel_mm is not None and not (np.isfinite(pixel_mm) and pixel_mm > 0):
            raise ValueError(f"pixel_mm must be a positive number of mm, got {pixel_mm!r}")
        self.pixel_mm = pixel_mm
        self.model = model
        self.T_bone_from_model = T_bone_from_model or RigidTransform.identity("bone", "bone")
        self.config = config
        self.stream = stream
        self.intrinsics: Intrinsics | None = None
        self._registrar: Registrar | None = None
        self._jobs: dict[int, FrameJob] = {}
        self._done: dict[int, _Done] = {}
        #: (initial, registered, quality) of the frames registered so far, for ``start="corrected"``
        self._pairs: dict[int, tuple[RigidTransform, RigidTransform, str]] = {}
        self.never_ready: list[dict] = []
        self.need_mask = "sm" in parse_metric(config.metric)
        given = stream.exposure_ms if stream.exposure_ms >= 0 else exposure_ms
        if given is not None and not (np.isfinite(given) and given >= 0):
            raise ValueError(f"exposure_ms must be >= 0, got {given!r}")
        #: The exposure time in use, ms (0: no smear).
        self.exposure_ms = float(given or 0.0)
        self._clock = clock
        self._held: dict[int, tuple[FrameJob, float]] = {}  # complete, waiting for frame k+1's initial pose
        self._inits: dict[int, tuple[int, RigidTransform]] = {}  # every frame's initial pose, for the smear
        self._last_init = -1

    @property
    def held(self) -> int:
        """Complete frames held for the next frame's initial pose (motion smear)."""
        return len(self._held)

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

    def add_init(self, index: int, T_cam_from_bone: RigidTransform, stamp_ns: int | None = None, *,
                 mine: bool = True) -> list[FrameJob]:
        """An initial pose; ``stamp_ns`` (its exposure time) is needed for the smear. ``mine`` False: a
        frame another worker registers, kept only for its neighbours' smear."""
        if stamp_ns is not None:
            self._inits[index] = (int(stamp_ns), T_cam_from_bone)
            self._last_init = max(self._last_init, index)
            while len(self._inits) > 16:
                self._inits.pop(min(self._inits))
        if not mine:
            return self._release()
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
                self._jobs.pop(k)
                if self.exposure_ms > 0:
                    self._held[k] = (j, self._clock() + self.stream.smear_wait_s)
                else:
                    out.append(j)
        return out + self._release()

    def tick(self, busy: bool = False) -> list[FrameJob]:
        """Held frames whose wait for the next initial pose is over (call it now and then).

        ``busy``: the worker has frames in hand. The wait then starts again: a ``--fast`` replay holds
        back while the worker is behind (the held frame counts as outstanding), so the next initial pose
        cannot come before the worker catches up, and a one-sided difference would be taken for nothing.
        """
        if busy:
            restart = self._clock() + self.stream.smear_wait_s
            self._held = {k: (j, max(d, restart)) for k, (j, d) in self._held.items()}
        return self._release()

    def flush(self) -> list[FrameJob]:
        """Every held frame, with whatever difference it can have now (the end of a stream)."""
        return self._release(everything=True)

    def _release(self, everything: bool = False) -> list[FrameJob]:
        out = []
        now = self._clock()
        for k in sorted(self._held):
            job, deadline = self._held[k]
            if everything or (k + 1) in self._inits or self._last_init > k or now >= deadline:
                del self._held[k]
                self._set_smear(job)
                out.append(job)
        return out

    def _set_smear(self, job: FrameJob) -> None:
        """The bone's image motion during ``job``'s exposure, from the initial poses of its neighbours."""
        k = job.index
        stamp = self._inits.get(k, (job.stamp_ns, job.T_init))[0]
        near = [self._inits.get(k - 1), (stamp, job.T_init), self._inits.get(k + 1)]
        if stamp is None or (near[0] is None and near[2] is None):
            job.smear, job.smear_px = "none", None
            return
        try:
            K = self._intrinsics_for(job.image.shape)
        except ValueError:  # an image the camera does not fit: the registration itself says why
            job.smear, job.smear_px = "none", None
            return
        centre = self.T_bone_from_model.apply(self.model.centre_mm)[None]
        t = np.array([np.nan if n is None else n[0] * 1e-9 for n in near])
        uv = np.array([[np.nan, np.nan] if n is None else project_points(centre, K, n[1])[0] for n in near])
        d = exposure_smear_px(t, uv, 1, self.exposure_ms * 1e-3)
        job.smear = {(True, True): "central", (True, False): "backward", (False, True): "forward"}[
            (near[0] is not None, near[2] is not None)]
        job.smear_px = (float(d[0]), float(d[1]))

    # ------------------------------------------------------------ work
    def _intrinsics_for(self, shape: tuple[int, int]) -> Intrinsics:
        K = self.intrinsics
        if K is None:
            raise ValueError("no calibrated intrinsics yet")
        if (K.height_px, K.width_px) != tuple(shape):
            K = K.scaled(shape[1] / K.width_px)
            if (K.height_px, K.width_px) != tuple(shape):
                raise ValueError(f"image is {shape[1]}x{shape[0]} px; the calibrated camera "
                                 f"{self.intrinsics.width_px}x{self.intrinsics.height_px} does not scale to it")
        return K

    def registrar_for(self, shape: tuple[int, int], config: RegisterConfig | None = None) -> Registrar:
        """The registrar of an image of ``shape`` (``config``: other settings than the stream's, for a young
        tracking frame, :func:`young_track_config`)."""
        K = self._intrinsics_for(shape)
        config = config or self.config
        if self._registrar is None or self._registrar.intrinsics != K:
            mc = None if self.pixel_mm is None else frame_metric_config(self.pixel_mm, self.intrinsics, K)
            self._registrar = Registrar(self.model, K, self.config, metric_config=mc)
        if config == self.config:
            return self._registrar
        return Registrar(self.model, K, config, metric_config=self._registrar.metric_config)

    def start_for(self, job: FrameJob) -> tuple[RigidTransform, str, int]:
        """The start pose of ``job``, which strategy gave it and how many registered frames it rests on."""
        if self.stream.start == "tracking":
            history = tracking_history({k: (d.T_init, d.result) for k, d in self._done.items()}, job.index,
                                       self.stream.tracking_max_gap, self.stream.tracking_window)
            if history:
                return consensus_tracking_start(history, job.T_init,
                                                centre_mm=self.T_bone_from_model.apply(self.model.centre_mm),
                                                depth_from_init=self.stream.tracking_depth == "init"), \
                    "tracking", len(history)
        if self.stream.corrects_initial_pose:
            T0, n = corrected_start(self._pairs, job.index, job.T_init)
            if n >= CORRECTION["min_pairs"]:
                return T0, "corrected", n
        return job.T_init, "init", 0

    def run(self, job: FrameJob) -> tuple[RegistrationResult, str]:
        """Register one ready frame; returns the result (poses in ``files.bone``'s frame) and the start
        strategy used."""
        T0, how, n_history = self.start_for(job)
        reg = self.registrar_for(job.image.shape, young_track_config(self.config, self.stream, n_history))
        fixed = reg.prepare(job.image, mask=job.mask, smear_px=job.smear_px) if job.smear_px is not None else None
        res = reg.register(job.image, T0 @ self.T_bone_from_model, mask=job.mask, fixed=fixed)
        if res.ok:
            T = res.T_cam_from_bone @ self.T_bone_from_model.inverse()
            res = replace(res, T_cam_from_bone=T, pose6=Pose6.from_T_cam_from_bone(T), T_start=T0)
        self._done[job.index] = _Done(job.index, res, job.T_init, how)
        if res.ok and res.quality in CORRECTION["quality"]:
            self._pairs[job.index] = (job.T_init, res.T_cam_from_bone, res.quality)
            while len(self._pairs) > self.stream.keep:  # the newest ``keep`` good frames
                self._pairs.pop(min(self._pairs))
        while len(self._done) > 8:  # tracking needs only the last few
            self._done.pop(min(self._done))
        return res, how

    def waiting(self) -> list[dict]:
        """Frames still waiting for a part, with what they wait for."""
        out = [{"index": k, "waiting_for": j.missing(self.need_mask, self.intrinsics)}
               for k, j in self._jobs.items()]
        out += [{"index": k, "waiting_for": [_HELD_FOR]} for k in self._held]
        return sorted(out, key=lambda r: r["index"])


@dataclass
class StreamTally:
    """Counts and per-frame records for the node's summary."""

    registered: int = 0
    failed: int = 0
    quality: dict = field(default_factory=lambda: {"good": 0, "check": 0, "poor": 0, "failed": 0})
    seconds: list = field(default_factory=list)
    evals: list = field(default_factory=list)
    frames: list = field(default_factory=list)

    def add(self, index: int, res: RegistrationResult, how: str, job: FrameJob | None = None) -> None:
        self.quality[res.quality] = self.quality.get(res.quality, 0) + 1
        if res.ok:
            self.registered += 1
            self.seconds.append(res.time_s)
            self.evals.append(res.n_evals)
        else:
            self.failed += 1
        self.frames.append({"index": index, "ok": res.ok, "reason": res.reason, "start": how,
                            "quality": res.quality, "score": res.score, "n_evals": res.n_evals,
                            "time_s": round(res.time_s, 3), "on_bound": list(res.on_bound),
                            "smear": job.smear if job is not None else "off",
                            "smear_px": None if job is None or job.smear_px is None
                            else [round(v, 2) for v in job.smear_px]})

    def summary(self) -> dict:
        return {"registered": self.registered, "failed": self.failed, "quality": dict(self.quality),
                "s_per_frame": float(np.mean(self.seconds)) if self.seconds else None,
                "evals_per_frame": float(np.mean(self.evals)) if self.evals else None,
                "frames": self.frames}
