"""``fluo eval init``: error conventions and the whole evaluation on a phantom (the marker interpolation
rule is tested in tests/common/test_markers.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fluo_init.evaluate import main, pose_errors


def test_pose_errors_axes_and_wrapping():
    true6 = np.array([[np.radians(179.0), 0.1, np.radians(90.0), 10.0, 1000.0, -5.0]])
    est6 = np.array([[np.radians(-179.0), 0.1, np.radians(92.0), 12.0, 960.0, -4.0]])
    dtr, drot = pose_errors(est6, true6)
    np.testing.assert_allclose(dtr, [[2.0, -40.0, 1.0]])
    # rotation errors about bone x (gamma), y (beta), z (alpha, wrapped across +-180)
    np.testing.assert_allclose(drot, [[2.0, 0.0, 2.0]], atol=1e-9)


def test_help_teaches(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "--construction" in text and "fluo eval init" in text and "Examples" in text


@pytest.fixture(scope="module")
def ideal_session(tmp_path_factory):
    G = pytest.importorskip("fluo_mocap_bringup.phantom.generator")
    from fluo_mocap_bringup.phantom.config import PhantomConfig

    out = tmp_path_factory.mktemp("walk_ideal")
    G.generate(PhantomConfig(kind="walk", difficulty="easy", seconds=1.0, scale=0.1, seed=5, ideal_markers=True,
                             progress=False), out)
    return out


def test_ideal_markers_phantom_within_a_tenth(ideal_session, tmp_path, capsys):
    assert main([str(ideal_session), "--json", "--plots", str(tmp_path / "plots")]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["camera"]["source"] == "truth" and r["frames"] >= 10
    for m in ("AD_AP", "THI"):
        s = r["methods"][m]
        assert s["frames"] == r["frames"] and s["frames_refused"] == 0
        # what is left with ideal (noise-free) markers is the chord error of the linear marker rule
        # (fluo_common.markers) at 100 Hz: 0.132 mm measured at the largest (was < 0.1 with a local cubic)
        assert max(s["max_abs_translation_error_mm"].values()) <= 0.14
        assert max(s["max_abs_rotation_error_deg"].values()) <= 0.1
        assert set(s["translation_error_mm"]) == {"x", "y", "z"} == set(s["rotation_error_deg"])
    assert r["method_difference"]["translation_mm"] < 0.01
    assert set(r["bias_corrected"]["translation_error_mm"]) == {"x", "y", "z"}
    assert (tmp_path / "plots" / "init_errors.png").is_file()


def test_thesis_construction_on_the_phantom_is_half_the_width_deep(ideal_session, capsys):
    assert main([str(ideal_session), "--json", "--construction", "thesis", "--bone-axis", "ras_superior"]) == 0
    r = json.loads(capsys.readouterr().out)
    s = r["methods"]["AD_AP"]
    half = r["config"]["epicondylar_width_mm"] / 2
    # lateral view: the epicondylar axis is close to the beam, so the offset is mostly depth (y)
    assert abs(s["signed_translation_error_mm"]["y"]) == pytest.approx(half, rel=0.15)
    # after bias correction the depth offset is gone
    assert r["bias_corrected"]["translation_error_mm"]["y"] < 1.0
