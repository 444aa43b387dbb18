"""Which model a session's registration renders (fluo_register.model) and the frame between the CT and
files.bone."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

from fluo_common.session import load_session
from fluo_common.transforms import RigidTransform
from fluo_register.model import session_model


def _session(root, *, ct: bool):
    (root / "bone").mkdir()
    mask = np.zeros((20, 16, 30), np.uint8)
    mask[5:15, 4:12, 3:27] = 1
    A = np.diag([1.0, 1.0, 1.0, 1.0])
    A[:3, 3] = [10.0, -5.0, 100.0]
    nib.save(nib.Nifti1Image(mask, A), str(root / "bone" / "femur.nii.gz"))
    files = "{c3d: trial.c3d, fluoro: fluoro, bone: bone/femur.nii.gz"
    if ct:
        # the same bone in a larger field of view: 4 voxels more on each side in i, 2 below in k
        hu = np.full((28, 16, 32), -20, np.int16)
        hu[9:19, 4:12, 5:29] = 1400
        B = A.copy()
        B[:3, 3] = [6.0, -5.0, 98.0]
        nib.save(nib.Nifti1Image(hu, B), str(root / "bone" / "ct.nii.gz"))
        files += ", bone_ct: bone/ct.nii.gz"
    (root / "trial.c3d").write_bytes(b"")
    (root / "fluoro").mkdir()
    (root / "session.yaml").write_text(
        "format: fluo-session/1\nkind: walk\nsubject: P001\ntrial: walk01\nleg: left\nview: lateral\n"
        f"sid_mm: 1400.0\npixel_spacing_mm: 1.28\npulse_channel: XRAY_SYNC\nfiles: {files}}}\n")
    return load_session(root)


def test_image_metrics_render_the_ct_and_poses_map_back(tmp_path):
    s = _session(tmp_path, ct=True)
    sm = session_model(s, "ncc")
    assert sm.source.startswith("files.bone_ct")
    # files.bone's centre voxel (9.5, 7.5, 14.5) sits at scanner (19.5, 2.5, 114.5); the CT's centre
    # (13.5, 7.5, 15.5) at (19.5, 2.5, 113.5): the CT frame is 1 mm lower in k
    assert np.allclose(sm.T_bone_from_model.t_mm, [0.0, 0.0, -1.0])
    T = RigidTransform.from_rotvec([0.1, -0.2, 0.3], [5.0, 1100.0, -20.0], to_frame="cam", from_frame="bone")
    back = sm.to_bone(sm.to_model(T))
    assert np.allclose(back.as_matrix(), T.as_matrix())
    # a point of the bone lands at the same camera position through either frame
    p_bone = np.array([[1.0, 2.0, 3.0]])
    p_model = sm.T_bone_from_model.inverse().apply(p_bone)
    assert np.allclose(sm.to_model(T).apply(p_model), T.apply(p_bone))
    assert session_model(s, "sm").source.startswith("files.bone (metric sm compares silhouettes")


def test_without_a_ct_every_metric_renders_files_bone(tmp_path):
    s = _session(tmp_path, ct=False)
    sm = session_model(s, "ned")
    assert sm.source == "files.bone (no files.bone_ct)"
    assert np.allclose(sm.T_bone_from_model.as_matrix(), np.eye(4))
    with pytest.raises(ValueError, match="unknown metric 'mi'"):
        session_model(s, "mi")
