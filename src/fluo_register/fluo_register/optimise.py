"""Bounded two-stage Powell registration of a bone model to one fluoroscopy frame (thesis 2.2.5).

The thesis refined the MoCap-based initial pose by maximising a similarity between the fluoroscopy
frame and a DRR with Powell's method, first over the translations, then over all six DoF, each DoF
bounded by ``max_error`` about the start (Table 2.2). We keep the bounds and the two stages, coarse then
fine (the thesis's translations-first order is an option, ``translations_first``, off because it was
measured to hurt), and add what it lacked:

Search parameters
-----------------
A local perturbation ``x = (tx, ty, tz, rx, ry, rz)`` of the start pose ``T0 = T_cam_from_bone``:
translations in mm along the *camera* axes (x in-plane horizontal, y out-of-plane along the beam,
z in-plane vertical), rotations in degrees about the *bone* axes (RAS) through the model's rotation
centre ``c`` near the knee (:attr:`fluo_register.render.RenderModel.centre_mm`)::

    R(x) = R0 @ Rot(rx, ry, rz)                 (a rotation vector about the bone axes, degrees)
    t(x) = t0 + R0 c - R(x) c + (tx, ty, tz)

so ``x = 0`` is the start, the bone's knee stays put when it turns, and Table 2.2's bounds mean what
they say (the volume centre, arbitrary for a real CT and ~60 mm proximal in the phantom, is not the
pivot). A rotation vector has no wrap-around; Euler angles appear only at the interfaces
(:class:`fluo_common.transforms.Pose6`). Powell works on ``x / bound`` in [-1, 1] per DoF.

Stages
------
1. The coarse stage, at the coarse pyramid scale, with NCC's high-pass widened
   (``coarse_highpass_factor``) so that its basin is wider than the fine metric's, over the DoFs the
   image fixes (``coarse_dofs``: all but depth), from the best of the start and a grid of in-plane
   probes about it (``probe_*``, :meth:`Registrar._best_probes`; with ``probe_keep_start`` from the start
   *and* the best probe) and from optional depth starts (``depth_starts_mm``). Each line search is
   local (``powell_step``): scipy's bounded Powell searches every line over the whole box and jumped
   to far minima (depth +-30-40 mm on realistic frames). With ``first_stages`` (or the thesis's
   ``translations_first``) each start first searches a subset of the DoFs alone.
2. All six DoF (``fine_dofs``) at the fine scale, in a narrower box (``fine_fraction`` of each bound
   about the best candidate, still clipped to the overall bounds), from the best *at the fine scale* of
   the coarse results and the start: the coarse scale's minimum is not always the fine one's, and a
   search must not end worse than it began.
3. ``fine_restarts`` further fine searches over all six DoF (``restart_dofs``), each from the last
   result with a fresh direction set in a box re-centred on it, while they improve the score by more
   than ``restart_min_gain``: Powell's directions collapse onto the DoFs that moved first, and the weak
   ones (the rotation about the long axis, depth with it) were left short of their minimum.

Depth
-----
The depth DoF moves the bone along the viewing ray through its rotation centre (``depth_along_ray``), so
a depth step changes the bone's image scale and leaves its image position alone (along the camera's y
axis it also shifts an off-axis bone in the image, which tx and tz must then take up: Powell sees a
valley where there is none). The searched cost adds a depth prior (``depth_prior_mm``,
``depth_prior_weight``): where the image fixes depth, the cost gains (0.01-0.1 of NCC) outweigh it; where
it does not (the legs crossing, a shallow frame), depth stays near the start instead of walking along the
flat beam direction. Measured (seed 5, NCC; Reference: 6 frames x 3 starts, start seeds 0 and 7, strict
band in brackets; MoCap-Normal: all 20 frames with an initial pose; Registrar runs):

==========================================================  ==============  =============  =============
variant                                                     Reference       MoCap-Normal   evaluations
==========================================================  ==============  =============  =============
one rotation restart, depth along y, no prior (before)      10, 10 (3, 5)   9/20 (5)       537, 477
three six-DoF restarts along the ray, no prior              9, 9 (7, 8)     10/20 (8)      771, 688
the same, depth along y, prior 0.005                        9, 12 (3, 6)    12/20 (9)      700, 642
along the ray, prior 0.005                                  12, 13 (5, 7)   12/20 (9)      684, 623
along the ray, prior 0.01                                   9, 13 (3, 6)    13/20 (10)     723, 634
along the ray, prior 0.02                                   10, 12 (2, 5)   13/20 (10)     711, 638
along the ray, prior 0.005, one rotation restart            10, 11 (6, 4)   8/20 (6)       526, 478
**prior 0.01, restarts while they gain > 0.002 (default)**  9, 13 (3, 6)    13/20 (10)     658, 605
==========================================================  ==============  =============  =============

Without the prior the six-DoF restarts let depth drift to +14..+27 mm on the leg-crossing and shallow
frames; with it the MoCap-Normal median depth error fell from 4.6 to 1.2 mm. On the five frames where
the fine stage had stopped 6 mm short in depth and 4-5 deg in rz (frames 10-12, 27, 28, each scoring
0.02-0.09 worse than the truth), three six-DoF restarts along the ray recovered 4 of 5, along y 1 of 5,
the ray without the restarts 0 of 5. Seed 8, MoCap-Normal over its 24 frames: 6 (4 before). The
default's restart threshold keeps the registration benchmark at 1.72 s (2.35 s with three restarts
always run, 2.21 s with two). Of the seven MoCap-Normal misses left on seed 5, five are the metric's
(the result scores better than the truth: frames 0, 8, 9, 24, 25) and two the search's (10, 26).

Why this shape (realistic phantom, seed 5, scale 0.25, NCC, frames scored in the lab frame): the fine
NCC is right at the truth (of 900 random poses outside the success band within +-6.2 mm in-plane,
+-30 mm in depth, +-6 deg, one scored as well as the truth), but its basin is narrow: at the thesis's
Reference starts (+-6.2 mm / +-4.2 deg) the cost is on its plateau (~1.0, no correlation), and along the
straight line to the truth it falls only in the nearer half. Along the beam the cost profile (the other
five DoFs re-optimised at each depth) is flat to 0.003-0.01 over +-15 mm, also at 0.64 mm pixels, so
the coarse stage holds depth: a free depth wandered 13-40 mm. Success from Reference starts (6 frames x
3 starts, start seeds 0 and 7): 7/18 and 4/18 with the local coarse search alone; with a 3 x 3 x 3 probe
grid (3 mm, 3 mm, 4 deg) 10/18 and 10/18 searching from the start and the best probe, 10/18 and 10/18 from
the best of the two (the default: 407-468 evaluations); with the 5 x 5 x 5 grid 8/18 and 11/18 (mean
in-plane errors 0.72-0.85 mm against 1.08-1.25, ~795 evaluations); with the coarse high-pass at 1x, 3x,
6x: 2, 7, 2 of 18; line steps of 0.05 and 0.1 of the bounds: 7 and 2 of 18; depth held in the fine stage
too: 7/18, 10/18; fewer evaluations (300 coarse, 100 fine): 8/18, 8/18.

The rotation restart (stage 3 before it searched all six DoF), measured the same way (start seeds 0 and
7, then the 6 MoCap-Normal starts): without it 10/18, 10/18 and 3/6, mean |rz| 1.85 and 1.65 deg, 469
and 408 evaluations; with one restart of the rotations 10/18, 10/18 and 5/6, mean |rz| 1.45 and 1.53 deg
(median 0.89 and 0.65 against 1.24 and 0.90), 537 and 477 evaluations; one restart of the five DoFs but
depth 11/18, 10/18 and 5/6 in 591 and 523 evaluations (1.9 s on the benchmark frame against 1.7 s); two
restarts of all six DoFs 10/18 on seed 0 with depth drifting (mean |ty| 6.33 against 4.11 mm); a wider
fine box instead (``fine_fraction`` 0.3) 10/18 with depth drifting too (5.83 mm); 100 instead of 150
fine evaluations with the restart 8/18 on seed 7. Tried and not kept, with the restart: the two best
probes as coarse starts (``probe_starts=2``) 10/18, 9/18 and 5/6 in ~50 % more evaluations; an
exhaustive in-plane search instead of the probe grid (one render per ``rx`` probe scored at every
whole-pixel shift within +-10 mm) 7/18 on seed 0.

Tilt kicks
----------
With ``tilt_kick_deg`` (off by default; ``fluo register --tilt-kick-deg``) the search is followed by
four more whole searches, from its result turned by that angle each way about two orthogonal axes
perpendicular to the viewing ray through the rotation centre (:meth:`Registrar._tilt_kicks`), each kick
from the best result so far; the best metric score among the results that lie within the bounds about
the original start wins. A single view sees these out-of-plane tilts least, and on a real radiograph
(Autoscoper's wrist, docs/registration.md "The wrist case") their valley holds shallow minima a few
degrees apart: more fine restarts stayed in the one they started in (1 of 4 starts converged), kicks of
3 deg brought all five perturbed starts within 1.62 deg (NCC) and 0.72 deg (GC) of the reference, in
five times the time. With ``tilt_kick_search="coarse"`` each kicked pose gets the coarse stage alone (no
probes) and only the best of the four, where it beats the result at the fine scale, goes through the fine
stage: 1.7 times a plain search's time on the benchmark frame (3.04 against 1.78 s; whole-search kicks
7.85 s). The stream registers the first frames of a track that way
(:attr:`fluo_register.stream.StreamConfig.young_kick_deg`; docs/registration.md, "Tracking from three
frames").

Quality
-------
Every result carries its evaluations, iterations, score and time, the DoFs that ended on a bound, the
costs of the other metrics at the start and at the result (do they agree that it improved?) and the
out-of-plane uncertainty from the cost's curvature along y (half-width of the parabola at which the
cost rises by ``curvature_rise``) and how much of the knee lies in the field of view (``knee_in_view``,
``knee_view_radius_mm``). ``quality`` is "good" with no bound hit, metrics agreeing, a depth half-width
below ``depth_halfwidth_ok_mm`` and the knee in view; "check" with one issue; "poor" with two, or with
the knee partly out of view alone; the quality basis lists them (``issues``).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from fluo_common.camera import Intrinsics, project_points
from fluo_common.transforms import Pose6, RigidTransform
from fluo_register.metrics import METRICS, FixedImage, MetricConfig, cost, parse_metric
from fluo_register.render import RenderModel, explainable_mask, project_bounds, render

__all__ = [
    "BOUNDS",
    "DEPTH_PROFILE_MM",
    "DOF",
    "Bounds",
    "RegisterConfig",
    "Registrar",
    "RegistrationResult",
    "consensus_tracking_start",
    "exposure_smear_px",
    "perturb",
    "perturbation_of",
    "tracking_start",
]

#: What each tilt kick searches (:attr:`RegisterConfig.tilt_kick_search`).
KICK_SEARCHES = ("whole", "coarse")

#: Names of the search parameters, in order.
DOF = ("tx", "ty", "tz", "rx", "ry", "rz")
#: Depth offsets along the viewing ray of :meth:`Registrar.depth_profile` (mm; ``fluo eval register --depth-scan``).
DEPTH_PROFILE_MM = (-6.0, -3.0, 0.0, 3.0, 6.0)


def _dof_names(text: str) -> list[str]:
    """The DoF names of a comma-separated list (``"tx, tz,rx"``), blanks dropped."""
    return [d.strip() for d in text.split(",") if d.strip()]


def _dof_mask(text: str) -> np.ndarray:
    """Boolean mask over :data:`DOF` of the names in ``text``, shape (6,)."""
    names = _dof_names(text)
    return np.array([d in names for d in DOF])


@dataclass(frozen=True)
class Bounds:
    """Search range about the start pose (thesis Table 2.2, ``max_error``).

    Attributes
    ----------
    name : str
    translation_mm : (float, float, float)
        Along the camera axes x (in-plane horizontal), y (out-of-plane, along the beam), z (in-plane
        vertical), mm.
    rotation_deg : (float, float, float)
        About the bone axes x, y, z (RAS) at the model's rotation centre, degrees.
    """

    name: str
    translation_mm: tuple[float, float, float]
    rotation_deg: tuple[float, float, float]

    def as_array(self) -> np.ndarray:
        """``(tx, ty, tz, rx, ry, rz)`` half-widths, mm and degrees, shape (6,)."""
        return np.array([*self.translation_mm, *self.rotation_deg], dtype=float)


#: Table 2.2 of the thesis.
BOUNDS = {
    "normal": Bounds("normal", (10.0, 40.0, 10.0), (20.0, 10.0, 10.0)),
    "large": Bounds("large", (15.0, 50.0, 15.0), (30.0, 15.0, 15.0)),
}


@dataclass(frozen=True)
class RegisterConfig:
    """Every default of a registration (ROS parameters and CLI flags fill it).

    Attributes
    ----------
    metric : {"wems", "ned", "sm", "ncc", "gc"} or a sum such as "sm+ned"
        The similarity driving the search (``sm`` needs a segmentation mask;
        :func:`fluo_register.metrics.parse_metric`). ``gc`` (gradient correlation) by default, ``ncc``
        until it: the same successes from MoCap starts on the phantom's walks, more of them in the strict
        band, and the real wrist's tilts (docs/registration.md, "Gradient correlation").
    bounds : {"normal", "large"}
        Table 2.2's ``max_error`` setting.
    coarse_scale, fine_scale : float
        Image scales of the pyramid (1 = the full image).
    depth_starts_mm : tuple of float
        Depth (camera y) offsets of extra coarse starts (the start itself is always one), clipped to the y
        bound. None by default: with -15 and +15 mm the four-frame test above ended on the same poses in
        twice the time.
    first_stages : str
        Subsets of the DoFs each coarse start searches alone first, in order: ``"tx,tz,rx"`` or
        ``"tx,tz,rx;ry,rz"`` (empty: none). Measured: ``"tx,tz,rx"`` did not help (1/12 against 2/12, four
        frames, with the earlier bounded coarse search).
    coarse_highpass_factor : float
        The coarse stage's NCC high-pass sigma, times the fine one's (:meth:`Registrar.coarse_metric_config`).
    coarse_dofs, fine_dofs : str
        The DoFs each stage searches (comma-separated names of :data:`DOF`); the others keep their value.
    powell_step : float or None
        Initial step of Powell's line searches, bound-normalised (0.05 = 0.5 mm in-plane, 2 mm in depth,
        0.5-1 deg); the box is kept by clipping plus a penalty outside it. None: scipy's bounded Powell,
        whose every line search spans the whole box.
    probe_starts : int
        How many of the best probes of the grid become extra coarse starts (0: no probing).
    probe_dofs : str
        The probed DoFs (comma-separated).
    probe_step : tuple of float
        Grid spacing of each probed DoF, mm or degrees.
    probe_levels : int
        The grid runs over ``-n..n`` steps per DoF: ``(2n + 1) ** len(probe_dofs)`` coarse evaluations
        (125 by default: +-6 mm in tx and tz, +-8 deg in rx). 1 (27 probes, +-3 mm) until the robust NCC;
        with it, 2 took MoCap-Normal from 18 to 19 of 20 frames on seed 5 and from 10 to 16 of 24 on seed 8
        (whose initial poses are 7-17 mm off in x), tracking 19 and 17 -> 19 and 19, at 1.86 s and 717
        evaluations a frame in the benchmark (docs/registration.md, "Robust NCC").
    probe_keep_start : bool
        Search from the start as well as from the best probes (twice the coarse work). Off: the start
        competes with the probes. Measured (6 frames x 3 starts, two start seeds, 5 x 5 x 5 grid): 8/18
        and 11/18 with it, 7/18 and 11/18 without, in 516 instead of ~795 evaluations.
    translations_first : bool
        The thesis's order: each coarse start first searches the translations alone, then all six DoF.
        Off by default: with a start that is off in rotation, the translations "correct" the rotation
        error and the six-DoF stage does not undo it (realistic phantom, NCC, four frames from Reference
        starts: rotations off by 10-18 deg on three of four with it, on one of four without it).
    fine_fraction : float
        The fine stage (and each restart) searches this fraction of each bound about its start.
    fine_restarts : int
        At most this many further fine searches over ``restart_dofs``, each from the previous one's
        result with a fresh direction set in a box re-centred on it; a result is taken when it improves
        the searched cost by more than ``ftol``, and the restarts stop after one that gained
        ``restart_min_gain`` or less (module docstring: measured).
    restart_dofs : str
        The DoFs the restarts search (comma-separated names of :data:`DOF`; those of ``fine_dofs``).
        All six by default: with depth along the ray and its prior, restarts that may move depth no
        longer let it drift (module docstring, "Depth").
    restart_min_gain : float
        No further restart once one improved the cost by this much or less (the result is still taken
        when it improved by more than ``ftol``): most frames are converged after the fine stage, and a
        restart there only costs time.
    depth_along_ray : bool
        The search's depth DoF moves the bone along the viewing ray through its rotation centre at the
        start pose, so that a depth step changes the bone's image scale and not its image position
        (``tx``, ``tz`` stay along the camera axes). Off: along the camera's y axis. The result's
        :attr:`RegistrationResult.x` is in camera axes either way.
    depth_prior_mm, depth_prior_weight : float
        A penalty ``weight * (d / depth_prior_mm) ** 2`` on the depth offset ``d`` (mm) from the start
        is added to the cost the search minimises (not to the reported :attr:`RegistrationResult.score`):
        where the image does not fix depth, depth stays near the start instead of drifting. 0.01 at
        3 mm is 0.028 of NCC at 5 mm, against cost gains of 0.01-0.1 where depth is seen and a MoCap
        start's depth error of about 1 mm on the phantom's walks (10 mm until the robust NCC; with both,
        MoCap-Normal 28 of 44 frames of seeds 5 and 8 against 21, docs/registration.md "Robust NCC").
        Weight 0: no prior.
    xtol, xtol_coarse, ftol : float
        Powell's tolerances: ``xtol`` (fine stage) and ``xtol_coarse`` (stages 1-2) in bound-normalised
        units (0.02 of Normal's bounds = 0.2 mm in-plane, 0.8 mm in depth, 0.2-0.4 deg), ``ftol``
        relative.
    max_evals_stage : int
        Cost evaluations allowed per coarse Powell run.
    max_evals_fine : int
        Cost evaluations allowed for the fine stage (full-resolution renders are ~5x dearer).
    max_cell_px : float
        Model pyramid level of each scale: the coarsest whose cells are at most this many pixels wide
        (:meth:`fluo_register.render.RenderModel.level_for_scale`).
    max_px_per_voxel : float
        Cells wider than this are split (:func:`fluo_register.render.render`). With 2 / 2.5 a full-
        resolution phantom frame (324 x 332) renders from level 1 in 6.4 ms, NCC 0.99997 against level 0
        (19 ms split, 25 ms level 0; 2-core development machine).
    curvature_rise : float
        Cost rise defining the depth half-width (quality).
    depth_halfwidth_ok_mm : float
        Depth half-width above which the result is flagged.
    knee_view_radius_mm : float
        The quality's view check: the rotation centre and eight points this far from it (in the image
        plane at its depth) must all lie in the detector's field of view, else the result is "poor"
        (``knee_out_of_view``): with the condyles cut by the image's edge or the intensifier's circle
        a lateral view no longer fixes the out-of-plane tilts (docs/registration.md, "The knee out of
        view").
    tilt_kick_deg : float
        0 (the default): one search. Otherwise, after the search, four more whole searches from its result
        turned by this angle each way about the two axes perpendicular to the viewing ray (the out-of-plane
        tilts, which a single view sees least); the best score wins, among the results within the bounds
        about the start (module docstring, "Tilt kicks"). Five times the time: for a single radiograph
        (``fluo register --tilt-kick-deg``); a stream kicks only the first frames of a track, with
        ``tilt_kick_search="coarse"`` (:attr:`fluo_register.stream.StreamConfig.young_kick_deg`).
    tilt_kick_search : {"whole", "coarse"}
        What each kick searches: ``"whole"`` (the default) a whole search (probes, coarse and fine stages)
        from the kicked pose, each kick from the best result so far; ``"coarse"`` the coarse stage alone
        from each kicked pose (no probes), and only the best of the four, if it scores better than the
        search's result at the fine scale, goes on through the fine stage and its restarts.
    """

    metric: str = "gc"
    bounds: str = "normal"
    coarse_scale: float = 0.5
    fine_scale: float = 1.0
    depth_starts_mm: tuple[float, ...] = ()
    translations_first: bool = False
    first_stages: str = ""
    coarse_highpass_factor: float = 3.0
    coarse_dofs: str = "tx,tz,rx,ry,rz"
    fine_dofs: str = "tx,ty,tz,rx,ry,rz"
    powell_step: float | None = 0.05
    probe_starts: int = 1
    probe_dofs: str = "tx,tz,rx"
    probe_step: tuple[float, ...] = (3.0, 3.0, 4.0)
    probe_levels: int = 2
    probe_keep_start: bool = False
    fine_fraction: float = 0.15
    fine_restarts: int = 3
    restart_min_gain: float = 0.002
    restart_dofs: str = "tx,ty,tz,rx,ry,rz"
    depth_along_ray: bool = True
    depth_prior_mm: float = 3.0
    depth_prior_weight: float = 0.01
    xtol: float = 5e-3
    xtol_coarse: float = 0.02
    ftol: float = 1e-4
    max_evals_stage: int = 400
    max_evals_fine: int = 150
    max_cell_px: float = 2.0
    max_px_per_voxel: float = 2.5
    curvature_rise: float = 0.002
    depth_halfwidth_ok_mm: float = 10.0
    knee_view_radius_mm: float = 25.0
    tilt_kick_deg: float = 0.0
    tilt_kick_search: str = "whole"

    def __post_init__(self) -> None:
        try:
            parse_metric(self.metric)
        except ValueError:
            raise ValueError(f"RegisterConfig.metric must be one of {', '.join(METRICS)} or a sum such as "
                             f"sm+ned; got {self.metric!r}") from None
        if self.bounds not in BOUNDS:
            raise ValueError(f"RegisterConfig.bounds must be one of {', '.join(BOUNDS)}; got {self.bounds!r}")
        for name in ("coarse_scale", "fine_scale"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ValueError(f"RegisterConfig.{name} must be in (0, 1], got {v}")
        probed = _dof_names(self.probe_dofs)
        if any(d not in DOF for d in probed) or len(self.probe_step) != len(probed):
            raise ValueError(f"RegisterConfig.probe_dofs ({self.probe_dofs!r}) must name DoFs of {', '.join(DOF)}, "
                             f"one probe_step each (got {len(self.probe_step)})")
        if self.probe_starts < 0 or self.probe_levels < 0 or self.fine_restarts < 0:
            raise ValueError("RegisterConfig.probe_starts, probe_levels and fine_restarts must be >= 0")
        if self.powell_step is not None and not self.powell_step > 0:
            raise ValueError(f"RegisterConfig.powell_step must be positive or None, got {self.powell_step!r}")
        if not self.coarse_highpass_factor > 0:
            raise ValueError("RegisterConfig.coarse_highpass_factor must be positive, got "
                             f"{self.coarse_highpass_factor}")
        for name in ("coarse_dofs", "fine_dofs", "restart_dofs"):
            names = _dof_names(getattr(self, name))
            if not names or any(d not in DOF for d in names):
                raise ValueError(f"RegisterConfig.{name} must name some of {', '.join(DOF)}; "
                                 f"got {getattr(self, name)!r}")
        for g in self.first_stages.split(";"):
            for d in _dof_names(g):
                if d and d not in DOF:
                    raise ValueError(f"RegisterConfig.first_stages: {d!r} is not one of {', '.join(DOF)}")
        if not self.depth_prior_mm > 0 or not self.depth_prior_weight >= 0:
            raise ValueError("RegisterConfig.depth_prior_mm must be positive and depth_prior_weight >= 0, got "
                             f"{self.depth_prior_mm} and {self.depth_prior_weight}")
        if not (math.isfinite(self.knee_view_radius_mm) and self.knee_view_radius_mm >= 0):
            raise ValueError(f"RegisterConfig.knee_view_radius_mm must be >= 0, got {self.knee_view_radius_mm}")
        if not 0 < self.fine_fraction <= 1:
            raise ValueError(f"RegisterConfig.fine_fraction must be in (0, 1], got {self.fine_fraction}")
        if self.tilt_kick_search not in KICK_SEARCHES:
            raise ValueError(f"RegisterConfig.tilt_kick_search must be one of {', '.join(KICK_SEARCHES)}; got "
                             f"{self.tilt_kick_search!r}")
        if not (math.isfinite(self.tilt_kick_deg) and 0.0 <= self.tilt_kick_deg <= 30.0):
            raise ValueError(f"RegisterConfig.tilt_kick_deg must be in [0, 30] degrees, got {self.tilt_kick_deg}")
        for name in ("max_evals_stage", "max_evals_fine"):
            if getattr(self, name) < 10:
                raise ValueError(f"RegisterConfig.{name} must be >= 10, got {getattr(self, name)}")


@dataclass(frozen=True)
class RegistrationResult:
    """The outcome of one frame's registration; ``ok`` False carries the reason.

    Attributes
    ----------
    ok : bool
    reason : str
    T_cam_from_bone : RigidTransform or None
    pose6 : Pose6 or None
        The result as DiffDRR-convention 6-DoF (ZXY Euler angles).
    T_start : RigidTransform
    x : ndarray, shape (6,)
        The result as a perturbation of the start (mm, degrees; :data:`DOF`).
    score : float
        Final cost (lower is better) of the metric used, at the fine scale.
    n_evals, n_iterations : int
    time_s : float
    on_bound : tuple of str
        The DoF names (``tx ty tz rx ry rz``) that ended within 2 % of their bound.
    quality : {"good", "check", "poor", "failed"}
    quality_basis : dict
        What the flag is based on: ``issues`` (the names of the issues found: ``on_bound``,
        ``metrics_disagree``, ``depth_flat``, ``knee_out_of_view``), ``score``, ``start_score``,
        ``on_bound``, ``knee_in_view`` (the fraction of the knee's nine view points in the field of
        view, :attr:`RegisterConfig.knee_view_radius_mm`), ``metrics_agree`` (every
        other metric's cost went down from start to result), ``other_metrics`` (their costs at start
        and result), ``depth_halfwidth_mm`` (out-of-plane uncertainty from the cost curvature),
        ``depth_vertex_mm`` (the same parabola's vertex: the depth offset from the result at which the
        image alone, the other DoFs held and without the prior, would put the rotation centre; a
        diagnostic, docs/registration.md "Tracking from three frames").
    metric : str
    """

    ok: bool
    reason: str = ""
    T_cam_from_bone: RigidTransform | None = None
    pose6: Pose6 | None = None
    T_start: RigidTransform | None = None
    x: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    score: float = float("nan")
    n_evals: int = 0
    n_iterations: int = 0
    time_s: float = 0.0
    on_bound: tuple[str, ...] = ()
    quality: str = "failed"
    quality_basis: dict = field(default_factory=dict)
    metric: str = ""

    def __bool__(self) -> bool:
        return self.ok

    def as_dict(self) -> dict:
        """JSON-ready summary (4x4 matrices in mm, the 6-DoF in degrees and mm)."""
        d = {"ok": self.ok, "reason": self.reason, "metric": self.metric, "score": self.score,
             "n_evals": self.n_evals, "n_iterations": self.n_iterations, "time_s": round(self.time_s, 4),
             "on_bound": list(self.on_bound), "quality": self.quality, "quality_basis": self.quality_basis,
             "x_mm_deg": dict(zip(DOF, np.round(self.x, 4).tolist(), strict=True))}
        if self.T_cam_from_bone is not None:
            d["T_cam_from_bone"] = self.T_cam_from_bone.as_matrix().tolist()
        if self.pose6 is not None:
            d["pose6"] = {"order": self.pose6.order,
                          "rotation_deg": np.degrees(self.pose6.rotation_rad).tolist(),
                          "translation_mm": self.pose6.translation_mm.tolist()}
        if self.T_start is not None:
            d["T_start"] = self.T_start.as_matrix().tolist()
        return d


def _rotvec_matrix(r: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation matrix of rotation vector ``r`` (rad), shape (3, 3); ~10x faster
    than scipy's Rotation for one vector (the search calls it once per cost evaluation)."""
    a = math.sqrt(float(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]))
    if a < 1e-12:
        return np.eye(3)
    k = r / a
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(a) * K + (1.0 - math.cos(a)) * (K @ K)


def perturb(T0: RigidTransform, x: np.ndarray, centre_mm: np.ndarray) -> RigidTransform:
    """The start pose ``T0`` (``T_cam_from_bone``) moved by ``x = (tx, ty, tz, rx, ry, rz)``.

    Parameters
    ----------
    T0 : RigidTransform
        ``T_cam_from_bone``.
    x : ndarray, shape (6,)
        Translations (mm) along the camera axes, rotation vector (degrees) about the bone axes.
    centre_mm : ndarray, shape (3,)
        Pivot of the rotation, bone frame (mm).

    Returns
    -------
    RigidTransform
        ``R = R0 Rot(r)``, ``t = t0 + R0 c - R c + (tx, ty, tz)`` (module docstring).
    """
    x = np.asarray(x, float).reshape(6)
    c = np.asarray(centre_mm, float).reshape(3)
    Rd = _rotvec_matrix(np.radians(x[3:]))
    R = T0.R @ Rd
    t = T0.t_mm + T0.R @ c - R @ c + x[:3]
    return RigidTransform(R, t, T0.to_frame, T0.from_frame)


def perturbation_of(T: RigidTransform, T0: RigidTransform, centre_mm: np.ndarray) -> np.ndarray:
    """Inverse of :func:`perturb`: the ``x`` (shape (6,), mm and degrees) with ``perturb(T0, x) = T``."""
    c = np.asarray(centre_mm, float).reshape(3)
    Rd = T0.R.T @ T.R
    r = np.degrees(Rotation.from_matrix(Rd).as_rotvec())
    dt = T.t_mm - (T0.t_mm + T0.R @ c - T.R @ c)
    return np.concatenate([dt, r])



def exposure_smear_px(times_s: np.ndarray, points_px: np.ndarray, index: int, exposure_s: float) -> np.ndarray:
    """The image motion of a point during one exposure, from its positions at the neighbouring exposures.

    The velocity is the central difference of the neighbours (one-sided where one is missing, NaN
    positions are missing), times the exposure: the smear of a pulsed fluoroscope's frame, whose image
    integrates the bone over the exposure (docs/registration.md, "motion blur").

    Parameters
    ----------
    times_s : ndarray, shape (N,)
        Exposure (pulse) times of consecutive frames, s.
    points_px : ndarray, shape (N, 2)
        The point's image position (column, row; px) at each, e.g. the rotation centre projected at the
        MoCap initial poses; NaN where a frame has none.
    index : int
        The frame.
    exposure_s : float
        Exposure time, s (>= 0).

    Returns
    -------
    ndarray, shape (2,)
        ``(d_col, d_row)`` px; zero when the frame or both neighbours have no position.
    """
    t = np.asarray(times_s, float)
    p = np.asarray(points_px, float).reshape(-1, 2)
    if not exposure_s >= 0:
        raise ValueError(f"exposure_s must be >= 0, got {exposure_s!r}")
    have = np.all(np.isfinite(p), axis=1) & np.isfinite(t)
    if not (0 <= index < len(p)) or not have[index]:
        return np.zeros(2)
    a = index - 1 if index > 0 and have[index - 1] else index
    b = index + 1 if index + 1 < len(p) and have[index + 1] else index
    if a == b or not t[b] > t[a]:
        return np.zeros(2)
    return (p[b] - p[a]) / (t[b] - t[a]) * float(exposure_s)

def tracking_start(T_registered_prev: RigidTransform, T_init_prev: RigidTransform,
                   T_init_cur: RigidTransform, *, depth_from_init_at_mm: np.ndarray | None = None
                   ) -> RigidTransform:
    """Start pose for frame k from frame k-1's registered pose, moved by the MoCap motion between the
    two exposures: ``T_start = T_init_k T_init_{k-1}^-1 T_reg_{k-1}`` (all ``T_cam_from_bone``).

    Parameters
    ----------
    T_registered_prev, T_init_prev, T_init_cur : RigidTransform
    depth_from_init_at_mm : ndarray, shape (3,), optional
        A bone point (the model's rotation centre): the start is then slid along the viewing ray through
        that point until the point's depth (camera y) is the current initial pose's. Single-plane
        registration does not determine depth (``docs/registration.md``), so carried from frame to frame
        it drifts (11 mm mean on a realistic phantom with NCC); the MoCap pose's depth does not drift.
        The image position of the point, which the registration does determine, is kept.
    """
    motion = T_init_cur @ T_init_prev.inverse()  # cam <- cam
    T = motion @ T_registered_prev
    if depth_from_init_at_mm is None:
        return T
    c = np.asarray(depth_from_init_at_mm, float).reshape(3)
    p = T.apply(c)
    y_init = float(T_init_cur.apply(c)[1])
    if not (p[1] > 0 and y_init > 0):
        return T
    return RigidTransform(T.R, T.t_mm + p * (y_init / p[1] - 1.0), T.to_frame, T.from_frame)


def consensus_tracking_start(history: list[tuple[RigidTransform, RigidTransform]], T_init_cur: RigidTransform,
                             *, centre_mm: np.ndarray, depth_from_init: bool = True) -> RigidTransform:
    """Tracking start from the last few registered frames: the medoid of their :func:`tracking_start`
    poses, so that one registration that went astray (and was not flagged) is outvoted instead of
    carried on.

    Parameters
    ----------
    history : list of (T_init, T_registered)
        ``T_cam_from_bone`` pairs of earlier frames, oldest first (:func:`tracking_history`).
    T_init_cur : RigidTransform
        The current frame's initial pose.
    centre_mm : ndarray, shape (3,)
        The model's rotation centre (bone frame): where the candidates are compared and, with
        ``depth_from_init``, whose depth the start takes from ``T_init_cur``.
    depth_from_init : bool

    Returns
    -------
    RigidTransform
        With one or two candidates the newest one's start (two cannot outvote each other); with more,
        the candidate whose summed distance to the others (centre displacement in mm plus rotation angle
        in degrees) is smallest, the newer on a tie. Each candidate is
        ``T_init_k T_init_j^-1 T_reg_j``, i.e. ``T_init_k`` corrected by frame j's offset between its
        initial and its registered pose; with one frame this is :func:`tracking_start`.
    """
    if not history:
        raise ValueError("consensus_tracking_start needs at least one registered frame")
    c = np.asarray(centre_mm, float).reshape(3)
    cands = [tracking_start(T_reg, T_init, T_init_cur, depth_from_init_at_mm=c if depth_from_init else None)
             for T_init, T_reg in history]
    if len(cands) <= 2:
        return cands[-1]
    pts = np.array([T.apply(c) for T in cands])
    n = len(cands)
    d = np.zeros((n, n))
    for a in range(n):
        for b in range(a + 1, n):
            ang = Rotation.from_matrix(cands[a].R.T @ cands[b].R).magnitude()
            d[a, b] = d[b, a] = float(np.linalg.norm(pts[a] - pts[b])) + math.degrees(ang)
    total = d.sum(axis=1)
    return cands[n - 1 - int(np.argmin(total[::-1]))]


#: Cost per squared bound-normalised unit outside the search box (local Powell, ``powell_step``).
_BOX_PENALTY = 10.0


class _Counter:
    def __init__(self):
        self.n = 0


class Registrar:
    """Registers one model in one camera, frame after frame (prepared once, reused).

    Parameters
    ----------
    model : RenderModel
    intrinsics : Intrinsics
        Calibrated intrinsics of the full-resolution image.
    config : RegisterConfig
    metric_config : MetricConfig, optional
        The metric's settings at scale 1 for the frames' pixel size (:meth:`MetricConfig.for_pixel_mm` of
        the detector's pixel spacing, mm); default :class:`MetricConfig`, whose lengths are those of 1.28 mm
        pixels (a 1296 x 1328 detector read at a quarter of its size).

    Notes
    -----
    Thesis 2.2.5 (two-stage bounded Powell), with the coarse-to-fine pyramid, depth starts and quality
    flags of the module docstring.
    """

    def __init__(self, model: RenderModel, intrinsics: Intrinsics, config: RegisterConfig = RegisterConfig(), *,
                 metric_config: MetricConfig | None = None):
        self.model = model
        self.intrinsics = intrinsics
        self.config = config
        #: The fine scale's metric settings of the frames prepared here (:meth:`prepare`): lengths in pixels
        #: of the frames' own size (:meth:`MetricConfig.for_pixel_mm`); default those of 1.28 mm pixels.
        self.metric_config = metric_config or MetricConfig()
        self.bounds = BOUNDS[config.bounds].as_array()
        self._depth_target_mm: float | None = None  # the depth prior's target in hand (register()); None: T0's

    # ------------------------------------------------------------------ helpers
    def _level(self, K: Intrinsics, T: RigidTransform) -> int:
        px_mm = self._centre_depth(T) / K.fx_px
        return self.model.level_for_scale(1.0, pixel_mm_at_bone=px_mm, max_cell_px=self.config.max_cell_px)

    def _objective(self, T0, fixed, K, metric, counter, lo, hi, level, free, base=None):
        """f(z): z are the free DoFs in bound-normalised units (x = z * bound); the others keep ``base``
        (bound-normalised, default the start)."""
        base = np.zeros(6) if base is None else np.asarray(base, float) * self.bounds

        def f(z):
            counter.n += 1
            xs = base.copy()
            xs[free] = np.clip(z, lo[free], hi[free]) * self.bounds[free]
            return self._cost_at(self._pose(T0, xs), fixed, K, metric, level) + self._prior(xs, T0)
        return f

    def _pose(self, T0: RigidTransform, xs: np.ndarray) -> RigidTransform:
        """The pose at search coordinates ``xs`` (mm, degrees; :data:`DOF`) about ``T0``: with
        ``depth_along_ray`` the depth offset moves the rotation centre along its viewing ray at ``T0`` (the
        in-plane offsets follow by ``d x0 / y0`` and ``d z0 / y0``), else along the camera's y axis."""
        p0 = self._ray_centre(T0) if xs[1] != 0.0 else None
        if p0 is not None:
            xs = np.array(xs, dtype=float)
            xs[0] += xs[1] * p0[0] / p0[1]
            xs[2] += xs[1] * p0[2] / p0[1]
        return perturb(T0, xs, self.model.centre_mm)

    def _ray_centre(self, T0: RigidTransform) -> np.ndarray | None:
        """With ``depth_along_ray``, the rotation centre at ``T0`` in the camera frame, ``(x0, y0, z0)`` mm,
        whose ray a depth step follows (in-plane by ``x0 / y0`` and ``z0 / y0`` per mm, :meth:`_pose` and its
        inverse :meth:`search_offset`); None when depth moves along the camera's y axis."""
        if not self.config.depth_along_ray:
            return None
        p0 = T0.R @ self.model.centre_mm + T0.t_mm
        return p0 if p0[1] > 0 else None

    def search_offset(self, T: RigidTransform, T0: RigidTransform) -> np.ndarray:
        """Where pose ``T`` lies in the search about start ``T0``: the inverse of the search's own
        parametrisation (:data:`DOF`: translations along the camera axes with depth along the rotation
        centre's ray, mm; rotation vector about the model axes, degrees).

        Parameters
        ----------
        T, T0 : RigidTransform
            ``T_cam_from_bone`` in this registrar's model frame: a pose (the truth, for an evaluation) and
            the start.

        Returns
        -------
        ndarray, shape (6,)
            The search coordinates ``xs`` with ``_pose(T0, xs) = T``; ``|xs| <= bounds`` in every DoF means
            the box about ``T0`` holds ``T`` (:meth:`holds`).
        """
        x = perturbation_of(T, T0, self.model.centre_mm)
        p0 = self._ray_centre(T0) if x[1] != 0.0 else None
        if p0 is not None:
            x[0] -= x[1] * p0[0] / p0[1]
            x[2] -= x[1] * p0[2] / p0[1]
        return x

    def holds(self, T: RigidTransform, T0: RigidTransform) -> bool:
        """Whether the search box about start ``T0`` (``RegisterConfig.bounds``) holds pose ``T``: what an
        evaluation asks of a start before it counts the start's miss against the registration."""
        return bool(np.all(np.abs(self.search_offset(T, T0)) <= self.bounds))

    def _centre_depth(self, T: RigidTransform) -> float:
        """Camera-y depth of the rotation centre at pose ``T``, mm."""
        return float((T.R @ self.model.centre_mm + T.t_mm)[1])

    def _prior(self, xs: np.ndarray, T0: RigidTransform) -> float:
        """The depth prior's penalty at search coordinates ``xs`` about ``T0`` (``depth_prior_*``): on the
        rotation centre's depth (``y`` at ``T0`` plus ``xs[1]``, which moves it along the ray or along y)
        from this registration's depth target (:meth:`register`'s ``depth_prior_from``, else its start)."""
        y0 = self._centre_depth(T0)
        d = float(xs[1]) + (0.0 if self._depth_target_mm is None else y0 - self._depth_target_mm)
        return self.config.depth_prior_weight * (d / self.config.depth_prior_mm) ** 2

    def _first_stages(self) -> list[tuple[str, ...]]:
        stages = [tuple(_dof_names(g)) for g in self.config.first_stages.split(";")
                  if g.strip()]
        if self.config.translations_first:
            stages.insert(0, ("tx", "ty", "tz"))
        return stages

    def _best_probes(self, T_start, fixed, K, level, counter) -> list[np.ndarray]:
        """Extra coarse starts: the ``probe_starts`` best of a grid of offsets of the probed DoFs
        (``probe_dofs``, each at ``-n..n`` times its ``probe_step``, ``n = probe_levels``) at the coarse
        scale, so that a start outside the metric's narrow basin still gets a start inside it."""
        cfg = self.config
        names = _dof_names(cfg.probe_dofs)
        idx = [DOF.index(d) for d in names]
        steps = np.asarray(cfg.probe_step, float)
        levels = np.arange(-cfg.probe_levels, cfg.probe_levels + 1, dtype=float)
        grids = np.meshgrid(*([levels] * len(idx)), indexing="ij")
        offsets = np.stack([g.ravel() for g in grids], axis=1) * steps[: len(idx)]
        scored = []
        for off in offsets:
            if not np.any(off):
                continue
            x = np.zeros(6)
            x[idx] = off
            x = np.clip(x, -self.bounds, self.bounds)
            counter.n += 1
            v = self._cost_at(self._pose(T_start, x), fixed, K, cfg.metric, level) + self._prior(x, T_start)
            scored.append((v, x / self.bounds))
        if not cfg.probe_keep_start:  # the start competes with the probes for the coarse searches
            counter.n += 1
            scored.append((self._cost_at(T_start, fixed, K, cfg.metric, level), np.zeros(6)))
        scored.sort(key=lambda t: t[0])
        return [z for _, z in scored[: cfg.probe_starts]]

    def _cost_at(self, T, fixed, K, metric, level):
        box = project_bounds(self.model, T, K, margin_px=3)
        r = None if box is None else render(self.model, T, K, level=level, box=box,
                                             max_px_per_voxel=self.config.max_px_per_voxel)
        ex = None if r is None else explainable_mask(self.model, T, K, box)
        return float(cost(metric, r, fixed, explainable=ex))

    def _powell(self, f, z0, lo, hi, counter, maxfev=None, xtol=None):
        opts = {"xtol": xtol or self.config.xtol_coarse, "ftol": self.config.ftol,
                "maxfev": maxfev or self.config.max_evals_stage}
        step = self.config.powell_step
        if step is None:  # scipy's bounded Powell: each line search spans the whole box
            res = minimize(f, z0, method="Powell", bounds=list(zip(lo, hi, strict=True)), options=opts)
            return np.clip(res.x, lo, hi), float(res.fun), int(res.nit)
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)

        def g(z):  # local line searches; the box is kept by clipping, and leaving it costs
            zc = np.clip(z, lo, hi)
            return f(zc) + _BOX_PENALTY * float(np.sum((z - zc) ** 2))

        res = minimize(g, np.clip(z0, lo, hi), method="Powell", options=opts | {"direc": np.eye(len(z0)) * step})
        zc = np.clip(res.x, lo, hi)
        return zc, float(f(zc)), int(res.nit)

    # ------------------------------------------------------------------ the search
    def register(self, image: np.ndarray, T_start: RigidTransform, *, mask: np.ndarray | None = None,
                 fixed: dict[float, FixedImage] | None = None,
                 depth_prior_from: RigidTransform | None = None) -> RegistrationResult:
        """Register ``image`` from ``T_start``.

        Parameters
        ----------
        image : ndarray, shape (H, W)
            The fluoroscopy frame at the intrinsics' size (bone darker than soft tissue).
        T_start : RigidTransform
            ``T_cam_from_bone`` to start from (initializer, tracking or a hand registration).
        mask : ndarray, shape (H, W), optional
            Femur segmentation (``/segment/mask``), needed by the ``sm`` metric.
        fixed : dict, optional
            Prepared :class:`FixedImage` of each stage (``{"coarse": ..., "fine": ...}``, from
            :meth:`prepare`), to share between several registrations of the same frame.
        depth_prior_from : RigidTransform, optional
            A pose whose rotation-centre depth (camera y) the depth prior pulls toward: the frame's MoCap
            initial pose when the start comes from elsewhere (a perturbed or a hand registration). None:
            the start's depth (module docstring, "Depth").

        Returns
        -------
        RegistrationResult
            ``ok`` False (with the reason) for an image of the wrong size, a missing mask for ``sm``,
            or a start pose that puts the bone outside the image.
        """
        t0 = time.perf_counter()
        cfg = self.config
        K = self.intrinsics
        img = np.asarray(image)
        if img.shape != (K.height_px, K.width_px):
            return RegistrationResult(False, f"image is {img.shape[1]}x{img.shape[0]} px, the camera "
                                      f"{K.width_px}x{K.height_px}", T_start=T_start, metric=cfg.metric)
        if "sm" in parse_metric(cfg.metric) and mask is None:
            return RegistrationResult(False, "metric 'sm' needs the segmentation mask (/segment/mask)",
                                      T_start=T_start, metric=cfg.metric)
        if project_bounds(self.model, T_start, K) is None:
            return RegistrationResult(False, "the start pose puts the bone outside the image or behind "
                                      "the source", T_start=T_start, metric=cfg.metric)
        fixed = fixed or self.prepare(img, mask=mask)
        self._depth_target_mm = self._centre_depth(depth_prior_from if depth_prior_from is not None else T_start)
        counter = _Counter()
        z6, searched, iters = self._search(T_start, fixed, counter)
        xs = z6 * self.bounds
        T = self._pose(T_start, xs)
        score = searched - self._prior(xs, T_start)  # the metric's cost, without the depth prior's penalty
        on_bound = tuple(d for d, v in zip(DOF, np.abs(z6), strict=True) if v >= 0.98)
        if cfg.tilt_kick_deg > 0:
            T, score, on_bound, it_k = self._kicked(T, score, on_bound, T_start, fixed, counter)
            iters += it_k
        x = perturbation_of(T, T_start, self.model.centre_mm)  # camera axes, as documented
        n_search = counter.n
        Kf = K.scaled(cfg.fine_scale)
        basis = self._quality_basis(T, T_start, x, score, fixed["fine"], Kf, self._level(Kf, T_start), counter)
        issues = [name for name, bad in (
            ("on_bound", bool(on_bound)), ("metrics_disagree", not basis["metrics_agree"]),
            ("depth_flat", not basis["depth_halfwidth_mm"] <= cfg.depth_halfwidth_ok_mm),
            ("knee_out_of_view", basis["knee_in_view"] < 1.0)) if bad]
        quality = ("good", "check")[len(issues)] if len(issues) < 2 else "poor"
        if "knee_out_of_view" in issues:
            quality = "poor"  # the condyles cut by the field of view: nothing to trust, nothing to track from
        basis["issues"] = issues
        basis["on_bound"] = list(on_bound)
        basis["search_evals"] = n_search
        return RegistrationResult(
            True, "", T, Pose6.from_T_cam_from_bone(T), T_start, x, score, counter.n, iters,
            time.perf_counter() - t0, on_bound, quality, basis, cfg.metric)

    def _kicked(self, T, score, on_bound, T_start, fixed, counter):
        """The tilt kicks after the search (module docstring, "Tilt kicks"): ``(T, score, on_bound,
        iterations)`` of the best result, the search's own unless a kick found a better one within the
        bounds about ``T_start``."""
        cfg = self.config
        iters = 0

        def take(T_k, z_k, s_k):
            T_r = self._pose(T_k, z_k * self.bounds)
            s_r = s_k - self._prior(z_k * self.bounds, T_k)
            z_r = perturbation_of(T_r, T_start, self.model.centre_mm) / self.bounds
            if s_r < score and np.all(np.abs(z_r) <= 1.0):  # a winner stays within the start's bounds
                return T_r, s_r, tuple(d for d, v in zip(DOF, np.abs(z_r), strict=True) if v >= 0.98)
            return None

        if cfg.tilt_kick_search == "whole":
            for kick in self._tilt_kicks(T):  # the axes at the first result, each kick from the best so far
                T_k = perturb(T, np.concatenate([np.zeros(3), kick]), self.model.centre_mm)
                z_k, s_k, it_k = self._search(T_k, fixed, counter)
                iters += it_k
                won = take(T_k, z_k, s_k)
                if won:
                    T, score, on_bound = won
            return T, score, on_bound, iters
        # "coarse": every kick runs the coarse stage alone, from the search's result; the best of them at
        # the fine scale goes through stages 2-3 when it beats the result there
        best = None
        for kick in self._tilt_kicks(T):
            T_k = perturb(T, np.concatenate([np.zeros(3), kick]), self.model.centre_mm)
            z_k, s_k, it_k = self._search(T_k, fixed, counter, probes=False, fine=False)
            iters += it_k
            if best is None or s_k < best[2]:
                best = (T_k, z_k, s_k)
        T_k, z_k, s_k = best
        if s_k - self._prior(z_k * self.bounds, T_k) < score:
            z_f, s_f, it_k = self._search(T_k, fixed, counter, z_fine=z_k)
            iters += it_k
            won = take(T_k, z_f, s_f)
            if won:
                T, score, on_bound = won
        return T, score, on_bound, iters

    def _tilt_kicks(self, T: RigidTransform) -> list[np.ndarray]:
        """Rotation vectors (degrees, bone axes) of the tilt kicks at pose ``T``: ``tilt_kick_deg`` each way
        about two orthogonal axes perpendicular to the viewing ray through the rotation centre, shape (3,)
        each, four in all."""
        p = T.apply(self.model.centre_mm)
        d = T.R.T @ (p / np.linalg.norm(p))  # the ray, in bone axes
        ref = np.eye(3)[int(np.argmin(np.abs(d)))]
        u = np.cross(d, ref)
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        k = self.config.tilt_kick_deg
        return [s * k * a for a in (u, v) for s in (1.0, -1.0)]

    def _search(self, T_start: RigidTransform, fixed: dict[float, FixedImage], counter: _Counter, *,
                probes: bool = True, fine: bool = True, z_fine: np.ndarray | None = None
                ) -> tuple[np.ndarray, float, int]:
        """One search from ``T_start`` (stages 1-3 of the module docstring): the result as bound-normalised
        search coordinates about ``T_start`` (shape (6,)), its searched cost at the fine scale (the depth
        prior included) and Powell's iterations. ``probes`` False: the coarse stage from the start alone;
        ``fine`` False: stop after the coarse stage (stage 1 and the fine-scale choice of its result);
        ``z_fine``: skip the coarse stage, stages 2-3 from these coordinates."""
        cfg = self.config
        K = self.intrinsics
        scales = (cfg.coarse_scale, cfg.fine_scale)
        Kc, Kf = K.scaled(scales[0]), K.scaled(scales[1])
        lev_c, lev_f = self._level(Kc, T_start), self._level(Kf, T_start)
        iters = 0
        one = np.ones(6)
        free6 = np.ones(6, dtype=bool)
        coarse_free = _dof_mask(cfg.coarse_dofs)
        f_fine = self._objective(T_start, fixed["fine"], Kf, cfg.metric, counter, -one, one, lev_f, free6)
        candidates = [np.zeros(6)]  # the start itself: a search must never end worse than it began
        use_probes = probes and cfg.probe_starts > 0
        starts = [np.zeros(6)] if cfg.probe_keep_start or not use_probes else []
        if z_fine is not None:
            candidates, starts = [np.asarray(z_fine, float)], []
        for dy in (d for d in cfg.depth_starts_mm if d != 0.0):
            z0 = np.zeros(6)
            z0[1] = np.clip(dy / self.bounds[1], -0.95, 0.95)
            starts.append(z0)
        if use_probes and z_fine is None:
            starts += self._best_probes(T_start, fixed["coarse"], Kc, lev_c, counter)
        for z_start in starts:
            z0 = z_start.copy()
            for names in self._first_stages():
                # the thesis's first stage (translations only) or the in-plane DoFs, then all six from there
                free_t = np.array([d in names for d in DOF])
                f_t = self._objective(T_start, fixed["coarse"], Kc, cfg.metric, counter, -one, one, lev_c, free_t,
                                      base=z0)
                zt, _, nit = self._powell(f_t, z0[free_t], -one[free_t], one[free_t], counter)
                iters += nit
                z0[free_t] = zt
            f_c = self._objective(T_start, fixed["coarse"], Kc, cfg.metric, counter, -one, one, lev_c, coarse_free,
                                  base=z0)
            zc, _, nit = self._powell(f_c, z0[coarse_free], -one[coarse_free], one[coarse_free], counter)
            iters += nit
            z0[coarse_free] = zc
            candidates.append(z0)
        # the fine stage starts from the best candidate AT THE FINE SCALE: the coarse scale's minimum is not
        # always the fine one's
        z6 = min(candidates, key=f_fine)
        if not fine:
            return z6, f_fine(z6), iters

        def fine_search(z, free):
            """Powell over the ``free`` DoFs in a box of ``fine_fraction`` about ``z`` (inside the bounds),
            the others held at ``z``: ``(z with the result, score, iterations)``."""
            lo = np.maximum(z - cfg.fine_fraction, -1.0)
            hi = np.minimum(z + cfg.fine_fraction, 1.0)
            f = self._objective(T_start, fixed["fine"], Kf, cfg.metric, counter, lo, hi, lev_f, free, base=z)
            zf, s, nit = self._powell(f, z[free], lo[free], hi[free], counter, cfg.max_evals_fine, cfg.xtol)
            z = z.copy()
            z[free] = zf
            return z, s, nit

        fine_free = _dof_mask(cfg.fine_dofs)
        z6, score, nit = fine_search(z6, fine_free)
        iters += nit
        restart_free = _dof_mask(cfg.restart_dofs) & fine_free
        for _ in range(cfg.fine_restarts if restart_free.any() else 0):
            # Powell's direction set has collapsed onto the DoFs it moved last: a fresh set, in a box
            # re-centred on the result (still inside the overall bounds), takes up the weak DoFs again
            zr, s_r, nit = fine_search(z6, restart_free)
            iters += nit
            gain = score - s_r
            if gain > cfg.ftol * abs(score):
                z6, score = zr, s_r
            if not gain > cfg.restart_min_gain:
                break
        return z6, score, iters

    def score(self, fixed: dict[float, FixedImage], T: RigidTransform) -> float:
        """The configured metric's cost of pose ``T`` at the fine scale, as :meth:`register` scores its result.

        Parameters
        ----------
        fixed : dict
            :meth:`prepare`'s fixed images of the frame.
        T : RigidTransform
            ``T_cam_from_bone`` in this registrar's model frame.

        Returns
        -------
        float
            Lower is better; comparable with :attr:`RegistrationResult.score` of the same frame (an
            evaluation compares the two at the true pose to tell a metric failure from a search failure).
        """
        cfg = self.config
        K = self.intrinsics.scaled(cfg.fine_scale)
        return self._cost_at(T, fixed["fine"], K, cfg.metric, self._level(K, T))

    def depth_profile(self, fixed: dict[float, FixedImage], T: RigidTransform,
                      offsets_mm: tuple[float, ...] = DEPTH_PROFILE_MM, *,
                      max_evals: int = 400) -> dict:
        """Where the image alone puts depth near pose ``T``: the configured metric at the fine scale along
        the rotation centre's viewing ray, the other five DoFs re-optimised at each depth, no depth prior.

        At each offset ``d`` (mm along the ray, :meth:`_pose`; positive away from the source) the five
        other DoFs start at ``T`` and are searched by Powell's method (tolerances 0.01 mm / deg, at most
        ``max_evals`` evaluations); the vertex of the least-squares parabola through the minima is the
        image's depth about ``T``. Held at the truth (``fluo eval register --depth-scan``) it measures the
        image's depth bias, what a free depth would converge to with the other DoFs right; the prior of
        :meth:`register` does not enter.

        Parameters
        ----------
        fixed : dict
            :meth:`prepare`'s fixed images of the frame (only ``"fine"`` is used).
        T : RigidTransform
            ``T_cam_from_bone`` in this registrar's model frame.
        offsets_mm : tuple of float
            Depth offsets along the ray, mm; at least three.

        Returns
        -------
        dict
            ``offsets_mm``, ``costs`` (the minimum at each offset), ``others`` (the five re-optimised DoFs
            there, mm and degrees, in :data:`DOF` order without ``ty``), ``vertex_mm`` (None when the
            parabola opens downwards: no depth minimum in the range), ``best_offset_mm`` and ``n_evals``.
        """
        d = np.asarray(offsets_mm, float)
        if d.size < 3:
            raise ValueError(f"depth_profile needs at least three offsets, got {offsets_mm!r}")
        K = self.intrinsics.scaled(self.config.fine_scale)
        level = self._level(K, T)
        metric = self.config.metric
        n = 0
        costs, others = [], []
        for off in d:
            def f(z, off=off):
                nonlocal n
                n += 1
                return self._cost_at(self._pose(T, np.array([z[0], off, z[1], z[2], z[3], z[4]])),
                                     fixed["fine"], K, metric, level)
            r = minimize(f, np.zeros(5), method="Powell", options={"xtol": 1e-2, "ftol": 1e-5, "maxfev": max_evals})
            costs.append(float(r.fun))
            others.append([round(float(v), 3) for v in r.x])
        a, b, _ = np.polyfit(d, np.asarray(costs), 2)
        vertex = float(-b / (2.0 * a)) if a > 0 else None
        return {"offsets_mm": d.tolist(), "costs": [round(c, 6) for c in costs], "others": others,
                "vertex_mm": None if vertex is None else round(vertex, 3),
                "best_offset_mm": float(d[int(np.argmin(costs))]), "n_evals": n}

    def prepare(self, image: np.ndarray, *, mask: np.ndarray | None = None,
                metric_config: MetricConfig | None = None,
                smear_px: tuple[float, float] | None = None) -> dict[float, FixedImage]:
        """The fixed image of both stages, ``{"coarse": ..., "fine": ...}`` (shared by several registrations
        of one frame).

        Parameters
        ----------
        image : ndarray, shape (H, W)
        mask : ndarray, shape (H, W), optional
        metric_config : MetricConfig, optional
            The fine scale's metric settings (default the registrar's :attr:`metric_config`; a real image's
            pixel size: :meth:`MetricConfig.for_pixel_mm`). The coarse scale takes the same with NCC's high-pass
            widened by :attr:`RegisterConfig.coarse_highpass_factor` (:meth:`coarse_metric_config`).
        smear_px : (float, float), optional
            The bone's image motion during the exposure (px at scale 1, :func:`exposure_smear_px`): the
            renderings are smeared the same way (:meth:`FixedImage.from_image`).
        """
        cfg = self.config
        fine = metric_config or self.metric_config
        return {"coarse": FixedImage.from_image(image, scale=cfg.coarse_scale, mask=mask,
                                                config=self.coarse_metric_config(fine), smear_px=smear_px),
                "fine": FixedImage.from_image(image, scale=cfg.fine_scale, mask=mask, config=fine,
                                              smear_px=smear_px)}

    def coarse_metric_config(self, fine: MetricConfig) -> MetricConfig:
        """The coarse stage's metric settings: ``fine`` with NCC's high-pass sigma times
        :attr:`RegisterConfig.coarse_highpass_factor` and the box padded by at least 3 of those sigmas."""
        hp = fine.ncc_highpass_px * self.config.coarse_highpass_factor
        return replace(fine, ncc_highpass_px=hp, pad_px=max(fine.pad_px, 3.0 * hp))

    def _quality_basis(self, T, T_start, x, score, fixed, K, level, counter) -> dict:
        cfg = self.config
        others = {}
        agree = True
        for m in METRICS:
            if m in parse_metric(cfg.metric) or (m == "sm" and not fixed.has_mask):
                continue
            a = self._cost_at(T_start, fixed, K, m, level)
            b = self._cost_at(T, fixed, K, m, level)
            counter.n += 2
            others[m] = {"start": round(a, 5), "result": round(b, 5)}
            agree = agree and b <= a
        start_score = self._cost_at(T_start, fixed, K, cfg.metric, level)
        # out-of-plane uncertainty: parabola through the cost at y -h, 0, +h
        h = 5.0
        fm = self._cost_at(self._pose(T, np.array([0, -h, 0, 0, 0, 0.0])), fixed, K, cfg.metric, level)
        fp = self._cost_at(self._pose(T, np.array([0, h, 0, 0, 0, 0.0])), fixed, K, cfg.metric, level)
        counter.n += 3
        a = (fp + fm - 2.0 * score) / (2.0 * h * h)
        halfwidth = float(np.sqrt(cfg.curvature_rise / a)) if a > 1e-12 else float("inf")
        # how much of the knee the image shows: the rotation centre and eight points about it in the image
        # plane, knee_view_radius_mm away at its depth, inside the detector's field of view
        depth = self._centre_depth(T)
        uv = project_points(self.model.centre_mm[None], K, T)[0]
        r = cfg.knee_view_radius_mm * K.fx_px / depth if depth > 0 else 0.0
        ang = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
        pts = np.vstack([uv, uv + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)])
        col, row = np.rint(pts[:, 0]).astype(int), np.rint(pts[:, 1]).astype(int)
        h_img, w_img = fixed.fov.shape
        ok = (col >= 0) & (col < w_img) & (row >= 0) & (row < h_img)
        seen = np.zeros(len(pts), dtype=bool)
        seen[ok] = fixed.fov[row[ok], col[ok]]
        # the same parabola's vertex: where the image alone puts depth, the other DoFs held (no prior)
        vertex = float(np.clip((fm - fp) / (4.0 * a * h), -2.0 * h, 2.0 * h)) if a > 1e-12 else float("nan")
        return {"score": round(score, 5), "start_score": round(start_score, 5), "metrics_agree": bool(agree),
                "other_metrics": others, "depth_halfwidth_mm": round(halfwidth, 2),
                "depth_vertex_mm": round(vertex, 3), "knee_in_view": round(float(seen.mean()), 3),
                "config": asdict(cfg)}
