"""The initializer on markers the phantom places (issue 13): independent code, realistic artefacts.

tests/init/test_init_pose.py places its markers with ``fluo_init.synthetic``, i.e. with the
initializer's own cube construction, so an error shared by both would pass unseen. Here the markers
come from phantom walk sessions (``fluo_mocap_bringup.phantom``: its own CGM2.5 marker model, STA,
placement errors, noise, occlusion gaps), are read back from the session's C3D and taken at the true
exposure instants with the project's one interpolation rule (``markers_at`` + ``marker_dicts``, as
the sync node does), and the estimate is compared with the phantom's true ``T_cam_from_bone``.

These are unit tests of the initializer's geometry, not evaluations: the camera handed to the
initializer is the TRUE ``truth.T_cam_from_mocap`` and the markers are taken at the TRUE exposure
instants, so that only the cube construction, its alignment and the chaining are under test (what a
lab gets, with its calibration and its pulses, is ``fluo eval init``'s business, tested in
test_init_evaluate.py). The bone model is the session's own ``bone/femur.nii.gz`` read as a lab would.

Sessions (one ``make_phantoms`` call, scale 0.1):

* ``ideal_left`` / ``ideal_right``: ``--ideal-markers`` (difficulty easy), the femur markers exactly
  where the thesis cubes are exact for the NIfTI, no STA, no noise, no gaps;
* ``realistic``: difficulty ``realistic`` (thigh STA with its rigid part, a conical thigh, knee-marker
  palpation and placement errors, 0.3 mm noise, occlusion gaps, a tilted bone model with 0.5 mm
  surface error). ``femur="procedural"`` is pinned so that the measured numbers do not depend on
  whether the shared TLEM2 mesh is present beside the checkout (the phantom falls back to the
  procedural femur without it); the marker artefacts, which are what this file tests, are the same.

Rotational per-DoF errors are differences of the DiffDRR "ZXY" Euler angles of ``Pose6`` (the
thesis tables' x_rt, y_rt, z_rt), translations those of ``t_used`` along the camera axes.
"""

from __future__ import annotations

import numpy as np
import pytest
from _segment_helpers import make_phantoms

from fluo_common.io.c3d import read_c3d
from fluo_common.io.volume import read_volume
from fluo_common.markers import marker_dicts, markers_at
from fluo_common.transforms import Pose6
from fluo_common.truth import load_truth
from fluo_init.cubes import required_markers
from fluo_init.pose import BoneModel, InitConfig, Initializer

METHODS = ("AD_AP", "THI")
EULER_ORDER = "ZXY"

SESSIONS = {
    "ideal_left": dict(ideal_markers=True, seconds=1.5, scale=0.1, seed=3),
    "ideal_right": dict(ideal_markers=True, seconds=1.5, scale=0.1, seed=4, leg="right"),
    "realistic": dict(difficulty="realistic", femur="procedural", seconds=2.0, scale=0.1, seed=7),
}

#: Ideal markers, largest per-frame error over all frames of both legs and both methods (seeds 3 and
#: 4). ``auto`` (the default bone axis, the shaft's principal axis): measured 0.1807 mm / 0.0823 deg
#: (left; right 0.109 mm / 0.020 deg); the PCA axis of the left volume is 0.07 deg off the volume's z
#: the ideal markers are built on. ``ras_superior`` (the thesis' [0, 0, 1], for which the ideal markers
#: are exact: 1e-6 mm with the truth's marker positions at the exposures): measured 0.1078 mm /
#: 0.0185 deg, the chord error of the linear marker rule at 100 Hz (fluo_common.markers).
IDEAL_MAX = {"auto": (0.2, 0.09), "ras_superior": (0.12, 0.02)}

#: Realistic session (seed 7, 2 s, 30 frames), mean absolute error per DoF over the estimated frames:
#: rotations (alpha, beta, gamma) in deg, translations (x, y, z) in mm, with the bone-model epicondyles
#: searched on the distal block (the default, fluo_init.cubes.DISTAL_MM). Measured:
#: AD_AP (25 frames): 6.465 1.332 4.666 deg, 6.304 1.039 2.418 mm;
#: THI   (24 frames): 6.463 0.750 3.666 deg, 5.461 0.746 2.342 mm.
#: With the thesis' whole band: AD_AP 6.191 0.815 4.992 deg, 7.042 0.694 3.104 mm; THI 6.192 0.275
#: 3.992 deg, 6.197 0.654 3.077 mm (on another realistic femur, seed 8, the whole band's epicondylar axis
#: was 20 deg off and the initial poses 26 deg: fluo_init.cubes.epicondyles_from_points).
REALISTIC_MAX_ROT_DEG = {"AD_AP": (6.9, 1.45, 5.0), "THI": (6.9, 0.83, 4.0)}
REALISTIC_MAX_TRANS_MM = {"AD_AP": (6.8, 1.15, 2.7), "THI": (5.9, 0.82, 2.6)}
#: Each realistic per-DoF mean error is at least this many times the ideal one (the artefacts are
#: really there); the smallest measured ratio is 14 (THI beta: 0.275 deg against 0.020 deg).
ARTEFACT_RATIO = 5.0
#: Frames refused for a missing marker in the realistic session (seed 7): 5 (AD_AP) and 6 (THI).


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("phantom_markers")
    paths = make_phantoms([(root / name, cfg) for name, cfg in SESSIONS.items()])
    return dict(zip(SESSIONS, paths, strict=True))


class _Run:
    """One session read as the initializer sees it, plus its answer key."""

    def __init__(self, session, leg: str, *, ideal: bool = False):
        self.ideal = ideal
        self.truth = load_truth(session)
        self.trial = read_c3d(session / "trial.c3d")
        self.volume = read_volume(session / "bone" / "femur.nii.gz")
        self.leg = leg
        # the markers at the true exposure instants, NaN where absent (the sync node's rule)
        self.values_mm = markers_at(self.trial.frame_times_ns(), self.trial.points_mm,
                                    self.truth.exposure_times_ns)
        assert self.values_mm.shape[0] == self.truth.T_cam_from_bone.shape[0]
        self._inits: dict[str, Initializer] = {}

    def initializer(self, bone_axis: str = "auto") -> Initializer:
        if bone_axis not in self._inits:
            # ideal markers sit where the thesis rule (the whole band) puts the epicondyles: the rule they
            # are exact for; the realistic session runs the default (the distal block, DISTAL_MM)
            kw = {"epicondyle_distal_mm": None} if self.ideal else {}
            cfg = InitConfig(leg=self.leg, bone_axis=bone_axis, **kw)
            self._inits[bone_axis] = Initializer(BoneModel.from_volume(self.volume, cfg), cfg)
        return self._inits[bone_axis]

    def estimate(self, method: str, bone_axis: str = "auto") -> list:
        init = self.initializer(bone_axis)
        wanted = required_markers(method, init.config.prefix)
        dicts = marker_dicts(self.values_mm, self.trial.labels, wanted=wanted)
        return [init.estimate(mk, self.truth.T_cam_from_mocap, shaft_method=method) for mk in dicts]

    def errors(self, results) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Over the frames estimated: ``(F, 2)`` (mm, deg) distances, ``(F, 3)`` signed ZXY angle
        differences (deg, wrapped), ``(F, 3)`` signed ``t_used`` differences (mm)."""
        dist, drot, dtr = [], [], []
        for i, r in enumerate(results):
            if not r.ok:
                continue
            T_true = self.truth.T_cam_from_bone_at(i)
            dist.append(r.T_cam_from_bone.distance_to(T_true))
            est = Pose6.from_T_cam_from_bone(r.T_cam_from_bone, order=EULER_ORDER)
            tru = Pose6.from_T_cam_from_bone(T_true, order=EULER_ORDER)
            drot.append((np.degrees(est.rotation_rad - tru.rotation_rad) + 180.0) % 360.0 - 180.0)
            dtr.append(est.translation_mm - tru.translation_mm)
        return np.array(dist).reshape(-1, 2), np.array(drot).reshape(-1, 3), np.array(dtr).reshape(-1, 3)


@pytest.fixture(scope="module")
def runs(sessions):
    return {name: _Run(path, SESSIONS[name].get("leg", "left"), ideal=SESSIONS[name].get("ideal_markers", False))
            for name, path in sessions.items()}


# ---------------------------------------------------------------- ideal markers, both legs
@pytest.mark.parametrize("bone_axis", ["auto", "ras_superior"])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["ideal_left", "ideal_right"])
def test_ideal_phantom_markers_give_the_true_pose_in_every_frame(runs, name, method, bone_axis):
    run = runs[name]
    results = run.estimate(method, bone_axis)
    assert len(results) >= 20
    refused = [(i, r.reason) for i, r in enumerate(results) if not r.ok]
    assert not refused, refused
    dist, _, _ = run.errors(results)
    max_mm, max_deg = IDEAL_MAX[bone_axis]
    assert dist[:, 0].max() < max_mm, f"{name} {method} {bone_axis}: {dist[:, 0].max():.4f} mm"
    assert dist[:, 1].max() < max_deg, f"{name} {method} {bone_axis}: {dist[:, 1].max():.4f} deg"
    # the cubes are congruent by construction whatever the markers
    assert max(r.cube_rms_mm for r in results) < 1e-6


def test_ideal_sessions_really_are_ideal_and_the_leg_is_the_right_one(runs):
    for name, prefix in (("ideal_left", "L"), ("ideal_right", "R")):
        run = runs[name]
        assert run.initializer().config.prefix == prefix
        wanted = (*required_markers("AD_AP", prefix), prefix + "THI")
        cols = [run.trial.labels.index(lab) for lab in wanted]
        true_cols = [run.truth.marker_labels.index(lab) for lab in wanted]
        # no gap, no noise, no STA: the C3D holds the rigidly attached marker centres
        assert run.trial.visible[:, cols].all()
        np.testing.assert_allclose(run.trial.points_mm[:, cols], run.truth.markers_true[:, true_cols], atol=1e-3)
    # the right femur's medial epicondyle has the smaller RAS x, the left one's the larger
    right, left = runs["ideal_right"].initializer().bone.cube, runs["ideal_left"].initializer().bone.cube
    assert right.medial_mm[0] < right.lateral_mm[0] and left.medial_mm[0] > left.lateral_mm[0]


# ---------------------------------------------------------------- realistic artefacts
@pytest.mark.parametrize("method", METHODS)
def test_realistic_artefacts_give_bounded_but_clearly_larger_errors(runs, method):
    run = runs["realistic"]
    dist, drot, dtr = run.errors(run.estimate(method))
    assert dist.shape[0] >= 20
    mean_rot = np.mean(np.abs(drot), axis=0)
    mean_tr = np.mean(np.abs(dtr), axis=0)
    msg = f"{method}: mean |rot| {np.round(mean_rot, 3)} deg, mean |t| {np.round(mean_tr, 3)} mm"
    assert np.all(mean_rot < REALISTIC_MAX_ROT_DEG[method]), msg
    assert np.all(mean_tr < REALISTIC_MAX_TRANS_MM[method]), msg
    ideal = runs["ideal_left"]  # same leg; the thesis rule its markers are exact for
    _, irot, itr = ideal.errors(ideal.estimate(method))
    assert np.all(mean_rot > ARTEFACT_RATIO * np.mean(np.abs(irot), axis=0)), msg
    assert np.all(mean_tr > ARTEFACT_RATIO * np.mean(np.abs(itr), axis=0)), msg


@pytest.mark.parametrize("method", METHODS)
def test_realistic_frames_with_a_marker_missing_are_refused_naming_it(runs, method):
    run = runs["realistic"]
    results = run.estimate(method)
    wanted = required_markers(method, "L")
    cols = [run.trial.labels.index(lab) for lab in wanted]
    absent = ~np.isfinite(run.values_mm[:, cols]).all(axis=2)  # (frames, wanted) at the instant
    refused = [i for i, r in enumerate(results) if not r.ok]
    assert refused, "seed 7 has occlusion gaps over the exposures: a refusal was expected"
    assert refused == list(np.flatnonzero(absent.any(axis=1)))
    for i in refused:
        r = results[i]
        expected = tuple(lab for lab, a in zip(wanted, absent[i], strict=True) if a)
        assert r.missing == expected, (i, r.reason)
        assert r.T_cam_from_bone is None and r.pose6 is None
        assert all(lab in r.reason for lab in r.missing), r.reason
    # an absence comes from a gap in the file: a C3D sample next to the instant is occluded
    ft = run.trial.frame_times_ns()
    for i, k in zip(*np.nonzero(absent), strict=True):
        t = run.truth.exposure_times_ns[i]
        lo, hi = np.searchsorted(ft, t, side="right") - 1, np.searchsorted(ft, t, side="left")
        if lo < 0 or hi >= ft.size:  # outside the recording: absent by the rule, nothing to look at
            continue
        assert not (run.trial.visible[lo, cols[k]] and run.trial.visible[hi, cols[k]]), (i, wanted[k])
