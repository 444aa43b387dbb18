"""The pendulum session (thesis 2.1.2): one marker swinging in the field of view, seen by both systems.

A 14 mm marker with a radio-opaque bead hangs on a 650 mm string from a pivot above the aim point and
swings in the plane perpendicular to the beam (mocap: along the camera's in-plane horizontal axis),
starting at 10-14 deg, damped with a 40 s time constant, with a small (5 %) elliptical out-of-plane
component. Its lowest point is the aim point, so it crosses the image centre. Label ``Pendulum:PEND``.
"""

from __future__ import annotations

import numpy as np

from fluo_common.transforms import RigidTransform
from fluo_mocap_bringup.phantom import lab
from fluo_mocap_bringup.phantom.markers import MarkerSpec
from fluo_mocap_bringup.phantom.scene import Scene

__all__ = ["PENDULUM_LABEL", "pendulum_scene"]

PENDULUM_LABEL = "PEND"
G_MM_S2 = 9810.0


def pendulum_scene(cfg, rng: np.random.Generator, aim: np.ndarray, T_cam_from_mocap: RigidTransform | None):
    if T_cam_from_mocap is None:
        src = cfg.source_distance_mm or lab.DEFAULT_SOURCE_DISTANCE_MM[cfg.view]
        T_cam_from_mocap = lab.camera_pose(cfg.view, leg_side=cfg.side, aim_mocap_mm=aim, source_distance_mm=src,
                                           rng=np.random.default_rng([cfg.seed, 17]))
    R = T_cam_from_mocap.inverse().R
    e_swing = R[:, 0] - R[:, 0][2] * np.array([0, 0, 1.0])
    e_swing /= np.linalg.norm(e_swing)
    e_out = np.cross(np.array([0, 0, 1.0]), e_swing)
    length = 650.0
    pivot = np.asarray(aim, float) + np.array([0, 0, length])
    theta0 = np.radians(rng.uniform(10, 14))
    omega = np.sqrt(G_MM_S2 / length)
    phi = rng.uniform(0, 2 * np.pi)
    tau = 40.0

    def position(t):
        t = np.asarray(t, float)
        th = theta0 * np.exp(-t / tau) * np.cos(omega * t + phi)
        ps = 0.05 * theta0 * np.exp(-t / tau) * np.sin(omega * t + phi)
        d = (np.sin(th)[:, None] * e_swing + np.sin(ps)[:, None] * e_out
             - (np.cos(th) * np.cos(ps))[:, None] * np.array([0, 0, 1.0]))
        return pivot + length * d

    def poses(t):
        p = position(np.atleast_1d(t))
        T = np.tile(np.eye(4), (p.shape[0], 1, 1))
        T[:, :3, 3] = p
        return {"pendulum": T}

    specs = [MarkerSpec(PENDULUM_LABEL, "pendulum", np.zeros(3))]
    extras = {"pendulum_label": PENDULUM_LABEL, "pivot_mocap_mm": pivot, "length_mm": length,
              "theta0_deg": float(np.degrees(theta0)), "period_s": float(2 * np.pi / omega)}
    return Scene(specs=specs, prefixes=["Pendulum:"], poses=poses, drivers=None, render_items=lambda t: [],
                 bead_labels={PENDULUM_LABEL}, aim_mocap_mm=np.asarray(aim, float), trial="pendulum01",
                 extras=extras, ideal=False)
