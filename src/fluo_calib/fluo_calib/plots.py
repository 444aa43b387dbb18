"""PNG figures in the style of thesis figures 3.1-3.4 (matplotlib, Agg backend, no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fluo_common.constants import NS_PER_S

__all__ = ["plot_box_reprojection", "plot_overlay", "plot_sync_series", "plot_trajectories", "plot_xcorr"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def plot_sync_series(xc, sample_times_ns, fluoro_heights, pulse_times_ns, path) -> Path:
    """Figure 3.1: normalised vertical position, MoCap (solid green) vs fluoroscopy (frames as blue
    dots, spline dashed blue); pulse instants as green dots on the MoCap curve."""
    plt = _plt()
    t0 = int(xc.t_ns[0])
    h = np.asarray(fluoro_heights, float)
    ok = np.isfinite(h)
    lo, hi = np.nanmin(h), np.nanmax(h)
    fig, ax = plt.subplots(figsize=(10, 3.8))
    tm = (xc.t_ns - t0) / NS_PER_S
    ax.plot(tm, xc.mocap_norm, "-", color="tab:green", lw=1.5, label="MoCap (Z)")
    ax.plot(tm, xc.fluoro_norm, "--", color="tab:blue", lw=1.2, label="fluoroscopy (spline)")
    ts = (np.asarray(sample_times_ns, np.int64)[ok] - t0) / NS_PER_S
    ax.plot(ts, (h[ok] - lo) / (hi - lo if hi > lo else 1), "o", color="tab:blue", ms=3, label="fluoroscopy frames")
    pt = (np.asarray(pulse_times_ns, np.int64) - t0) / NS_PER_S
    sel = (pt >= tm[0]) & (pt <= tm[-1])
    ax.plot(pt[sel], np.interp(pt[sel], tm, xc.mocap_norm), "o", color="tab:green", ms=3, label="MoCap pulses")
    ax.set_xlabel("time (s, MoCap clock)")
    ax.set_ylabel("normalised vertical position")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Temporal synchronisation: pendulum marker (thesis fig. 3.1)")
    return _save(fig, path)


def plot_xcorr(xc, path) -> Path:
    """Figure 3.2: correlation coefficient vs lag (ms), dashed line at the peak."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    ax.plot(xc.lags_ms, xc.r, "o-", color="tab:blue")
    ax.axvline(0.0, color="grey", ls=":", lw=1)
    ax.axvline(xc.peak_lag_ms, color="tab:red", ls="--", lw=1,
               label=f"peak {xc.peak_lag_ms:.2f} ms, r = {xc.peak_r:.3f}")
    ax.set_xlabel("lag (ms)")
    ax.set_ylabel("correlation coefficient r")
    ax.legend(fontsize=8)
    ax.set_title("Cross-correlation MoCap vs fluoroscopy (thesis fig. 3.2)")
    return _save(fig, path)


def plot_trajectories(report, path, *, label: str | None = None) -> Path:
    """Figure 3.3: projected (red) vs detected (blue) marker image trajectories, green error lines."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 6))
    for f in report.frames:
        for lab in f.errors_px:
            if label is not None and lab != label:
                continue
            p, d = f.projected_px[lab], f.detected_px[lab]
            ax.plot([p[0], d[0]], [p[1], d[1]], "-", color="tab:green", lw=0.8)
            ax.plot(*p, "o", color="tab:red", ms=3)
            ax.plot(*d, "o", color="tab:blue", ms=3)
    ax.plot([], [], "o", color="tab:red", label="projected (MoCap)")
    ax.plot([], [], "o", color="tab:blue", label="detected (image)")
    ax.plot([], [], "-", color="tab:green", label="error")
    ax.invert_yaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    s = report.summary()
    ax.set_title(f"Projection check (thesis fig. 3.3): mean {s['error_px_mean']:.2f} px")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_overlay(image, frame, path) -> Path:
    """Figure 3.4: one frame with projected markers (red dots), detected centres (green circles) and
    blue error lines."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 7))
    img = np.asarray(image)
    ax.imshow(img, cmap="gray")
    pts = np.array([*frame.projected_px.values(), *frame.detected_px.values()]).reshape(-1, 2)
    if pts.size:  # zoom on the markers (a bead is a few pixels of a large frame)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        half = max(60.0, 0.6 * float(np.max(hi - lo)))
        mid = 0.5 * (lo + hi)
        ax.set_xlim(max(mid[0] - half, -0.5), min(mid[0] + half, img.shape[1] - 0.5))
        ax.set_ylim(min(mid[1] + half, img.shape[0] - 0.5), max(mid[1] - half, -0.5))
    for lab, p in frame.projected_px.items():
        ax.plot(*p, "o", color="red", ms=3)
        if lab in frame.detected_px:
            d = frame.detected_px[lab]
            ax.plot(*d, "o", mfc="none", mec="lime", ms=9)
            ax.plot([p[0], d[0]], [p[1], d[1]], "-", color="deepskyblue", lw=1)
    ax.set_title(f"frame {frame.index}: projected (red) vs detected (green) (thesis fig. 3.4)")
    ax.axis("off")
    return _save(fig, path)


def plot_box_reprojection(bc, path) -> Path:
    """Box image with annotated/detected markers and the PnP reprojections."""
    from fluo_common.camera import project_points

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(bc.image, cmap="gray")
    labs = list(bc.points_px)
    P = np.array([bc.points_mocap_mm[k] for k in labs])
    proj = project_points(P, bc.calibration.intrinsics, bc.calibration.T_cam_from_mocap)
    for k, q in zip(labs, proj, strict=True):
        p = bc.points_px[k]
        ax.plot(*p, "o", mfc="none", mec="lime", ms=9)
        ax.plot(*q, "+", color="red", ms=8)
        ax.annotate(k, p, color="yellow", fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.set_title(f"box: observed (green) vs reprojected (red), mean {bc.pnp.mean_px:.2f} px")
    ax.axis("off")
    return _save(fig, path)
