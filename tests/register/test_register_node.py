"""RegistrationNode with real rclpy: camera, initial poses and images fed by hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

import fluo_common.ros  # noqa: F401  (AMENT_PREFIX_PATH)

rclpy = pytest.importorskip("rclpy")
nib = pytest.importorskip("nibabel")

from _register_helpers import femur_like_volume  # noqa: E402
from _ros import spin_until  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from fluo_common.camera import Intrinsics  # noqa: E402
from fluo_common.frames import CAM  # noqa: E402
from fluo_common.ros.messages import (  # noqa: E402
    image_to_msg,
    intrinsics_to_camera_info,
    msg_to_image,
    pose_msg_to_transform,
    transform_to_pose_msg,
)
from fluo_common.ros.qos import qos_for  # noqa: E402
from fluo_common.transforms import RigidTransform  # noqa: E402
from fluo_register.optimise import RegisterConfig, Registrar, perturb  # noqa: E402
from fluo_register.render import RenderModel, render  # noqa: E402

pytestmark = pytest.mark.ros

K = Intrinsics.from_sid(sid_mm=1400.0, pixel_spacing_mm=1.28, width_px=160, height_px=160)
R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("walk")
    vol = femur_like_volume()
    (root / "bone").mkdir()
    nib.save(nib.Nifti1Image(vol.data.astype(np.uint8), np.diag([0.8, 0.8, 0.8, 1.0])),
             str(root / "bone" / "femur.nii.gz"))
    (root / "trial.c3d").write_bytes(b"")  # the registration reads neither of these
    (root / "fluoro").mkdir()
    (root / "session.yaml").write_text(
        "format: fluo-session/1\nkind: walk\nsubject: P001\ntrial: walk01\nleg: left\nview: lateral\n"
        "sid_mm: 1400.0\npixel_spacing_mm: 1.28\npulse_channel: XRAY_SYNC\n"
        "files: {c3d: trial.c3d, fluoro: fluoro, bone: bone/femur.nii.gz}\n")
    return root, RenderModel.from_volume(vol)


def _close(node, ex, src) -> None:
    """The node's summary written, the executor and both nodes gone."""
    node.close()
    ex.shutdown()
    node.destroy_node()
    src.destroy_node()


def test_registration_node_registers_each_frame_with_an_initial_pose(ctx, session, tmp_path):
    from fluo_register.nodes.registration_node import RegistrationNode

    root, model = session
    summary = tmp_path / "reg.json"
    node = RegistrationNode(context=ctx, parameter_overrides=[
        Parameter("session", value=str(root)), Parameter("metric", value="ned"),
        Parameter("max_evals_stage", value=60), Parameter("summary_json", value=str(summary))])
    src = rclpy.create_node("feeder", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(src)
    poses: list[PoseStamped] = []
    overlays: list[Image] = []
    try:
        src.create_subscription(PoseStamped, "/register/pose", poses.append, qos_for("/register/pose"))
        src.create_subscription(Image, "/register/overlay", overlays.append, qos_for("/register/overlay"))
        p_info = src.create_publisher(CameraInfo, "/calib/camera_info", qos_for("/calib/camera_info"))
        p_init = src.create_publisher(PoseStamped, "/init/pose", qos_for("/init/pose"))
        p_img = src.create_publisher(Image, "/sync/image", qos_for("/sync/image"))
        assert spin_until(ex, lambda: p_img.get_subscription_count() > 0 and p_init.get_subscription_count() > 0)
        truths, images = {}, {}
        for k in (3, 4, 5):
            T = RigidTransform(R, np.array([2.0 * k - 8, 1100.0, 10.0]), CAM, "bone")
            truths[k] = T
            noise = np.random.default_rng(k).normal(0.0, 15.0, (160, 160))
            img = np.clip(3700 - 40 * render(model, T, K).full() + noise, 0, 4095).astype(np.uint16)
            images[k] = img
            # images first, before the camera: nothing may be registered without the calibration
            p_img.publish(image_to_msg(img, 1_000_000_000 + k, frame="xray_detector", index=k))
        starts = {k: perturb(truths[k], [2.0, 5.0, -1.5, 1.0, 0, 0], model.centre_mm) for k in (3, 5)}
        for k, T0 in starts.items():  # frame 4 never gets an initial pose (its markers were missing)
            p_init.publish(transform_to_pose_msg(T0, 1_000_000_000 + k, index=k))
        spin_until(ex, lambda: False, timeout_s=0.5)
        assert poses == []
        p_info.publish(intrinsics_to_camera_info(K, 1_000_000_000, frame="xray_detector"))
        assert spin_until(ex, lambda: len(poses) == 2 and len(overlays) == 2 and node.idle(), timeout_s=120)
        spin_until(ex, lambda: False, timeout_s=0.3)
        got = {}
        for m in poses:
            T, stamp, index = pose_msg_to_transform(m, child_frame="bone")
            assert stamp == 1_000_000_000 + index and T.to_frame == CAM
            got[index] = T
        assert sorted(got) == [3, 5]
        # the node is plumbing: its poses are the core's for the same inputs (accuracy has its own tests),
        # the model read from the same file (NIfTI stores the spacing as float32: 0.8 + 1.2e-8 mm, which
        # the search's local line searches carry into a 0.1 mm different result)
        from fluo_common.io.volume import read_volume

        same = RenderModel.from_volume(read_volume(root / "bone" / "femur.nii.gz"))
        reg = Registrar(same, K, RegisterConfig(metric="ned", max_evals_stage=60))
        for k, T in got.items():
            T0, _, _ = pose_msg_to_transform(transform_to_pose_msg(starts[k], 0, index=k), child_frame="bone")
            expected = reg.register(images[k], T0).T_cam_from_bone
            dt, dr = T.distance_to(expected.relabel(to_frame=CAM))
            assert dt < 1e-3 and dr < 1e-4, (dt, dr)  # metres on the wire: float64 round trip
        ov, _, idx = msg_to_image(overlays[0])
        assert ov.dtype == np.uint8 and ov.shape == (160, 160) and (ov == 255).any() and idx in (3, 5)
    finally:
        _close(node, ex, src)
    s = json.loads(summary.read_text())
    assert s["registered"] == 2 and s["published"] == 2 and s["dropped"] == 0
    assert s["never_ready"] == [{"index": 4, "waiting_for": ["initial pose (/init/pose)"]}]
    assert [f["index"] for f in s["frames"]] == [3, 5] and all(f["start"] == "init" for f in s["frames"])


@pytest.mark.parametrize("start", ["tracking", "corrected"])
def test_tracking_needs_one_worker(ctx, session, start):
    """Both starts use the earlier frames' results, which another worker would register."""
    from fluo_register.nodes.registration_node import RegistrationNode

    root, _ = session
    with pytest.raises(ValueError, match=f"start:={start} needs worker_count:=1"):
        RegistrationNode(context=ctx, parameter_overrides=[
            Parameter("session", value=str(root)), Parameter("start", value=start),
            Parameter("worker_count", value=2)])


def test_with_an_exposure_time_each_frame_waits_for_its_neighbour_and_is_smeared(ctx, session, tmp_path):
    from fluo_register.nodes.registration_node import RegistrationNode
    from fluo_register.stream import RegisterStream, StreamConfig

    root, model = session
    summary = tmp_path / "reg.json"
    node = RegistrationNode(context=ctx, parameter_overrides=[
        Parameter("session", value=str(root)), Parameter("metric", value="ned"),
        Parameter("max_evals_stage", value=30), Parameter("exposure_ms", value=6.0),
        Parameter("smear_wait_s", value=0.5), Parameter("summary_json", value=str(summary)),
        # as in the graph: ROS time is the replay's /clock, which stops with the replay (here: never
        # starts), and the last frame's wait must still end
        Parameter("use_sim_time", value=True)])
    src = rclpy.create_node("feeder", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(src)
    poses: list[PoseStamped] = []
    try:
        src.create_subscription(PoseStamped, "/register/pose", poses.append, qos_for("/register/pose"))
        p_info = src.create_publisher(CameraInfo, "/calib/camera_info", qos_for("/calib/camera_info"))
        p_init = src.create_publisher(PoseStamped, "/init/pose", qos_for("/init/pose"))
        p_img = src.create_publisher(Image, "/sync/image", qos_for("/sync/image"))
        assert spin_until(ex, lambda: p_img.get_subscription_count() > 0 and p_init.get_subscription_count() > 0)
        p_info.publish(intrinsics_to_camera_info(K, 1_000_000_000, frame="xray_detector"))
        spin_until(ex, lambda: node.stream.intrinsics is not None)
        images, inits = {}, {}
        for k in (3, 4, 5):  # a fast swing: 30 mm per frame along the image's x
            T = RigidTransform(R, np.array([30.0 * (k - 4), 1100.0, 10.0]), CAM, "bone")
            images[k] = np.clip(3700 - 40 * render(model, T, K).full(), 0, 4095).astype(np.uint16)
            inits[k] = perturb(T, [1.0, 3.0, -1.0, 0.5, 0, 0], model.centre_mm)
            p_img.publish(image_to_msg(images[k], 1_000_000_000 + k * 66_666_667, frame="xray_detector", index=k))
            p_init.publish(transform_to_pose_msg(inits[k], 1_000_000_000 + k * 66_666_667, index=k))
        # the last frame waits for a frame 6 that never comes, then goes one-sided: busy until then
        assert spin_until(ex, lambda: node.stream.held == 1, timeout_s=30)
        assert not node.idle()
        assert spin_until(ex, lambda: len(poses) == 3 and node.idle(), timeout_s=120)
        got = {pose_msg_to_transform(m, child_frame="bone")[2]: m for m in poses}
    finally:
        _close(node, ex, src)
    s = json.loads(summary.read_text())
    assert s["exposure_ms"] == 6.0 and s["exposure_source"] == "parameter exposure_ms"
    assert [(f["index"], f["smear"]) for f in s["frames"]] == [(3, "forward"), (4, "central"), (5, "backward")]
    # 30 mm per 66.7 ms for 6 ms is 2.7 mm, magnified 1400/1100 over 1.28 mm pixels: 2.68 px along x,
    # above the 2.5 px from which the metric smears
    assert all(2.6 < abs(f["smear_px"][0]) < 2.75 and abs(f["smear_px"][1]) < 0.05 for f in s["frames"])
    # the poses are the core's for the same inputs in the same order
    from fluo_common.io.volume import read_volume

    same = RenderModel.from_volume(read_volume(root / "bone" / "femur.nii.gz"))
    core = RegisterStream(same, RegisterConfig(metric="ned", max_evals_stage=30), StreamConfig(exposure_ms=6.0))
    core.set_intrinsics(K)
    jobs = []
    for k in (3, 4, 5):
        core.add_image(k, 1_000_000_000 + k * 66_666_667, images[k])
        T0, _, _ = pose_msg_to_transform(transform_to_pose_msg(inits[k], 0, index=k), child_frame="bone")
        jobs += core.add_init(k, T0, 1_000_000_000 + k * 66_666_667)
    jobs += core.flush()
    for j in jobs:
        T, _, _ = pose_msg_to_transform(got[j.index], child_frame="bone")
        dt, dr = T.distance_to(core.run(j)[0].T_cam_from_bone.relabel(to_frame=CAM))
        assert dt < 1e-3 and dr < 1e-4, (j.index, dt, dr)
