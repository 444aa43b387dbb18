"""``fluo register``: register a bone model to one radiograph, or render a pose to look at it.

Usage::

    fluo register IMAGE --bone MODEL --camera CAM --start POSE.json [--metric ned|wems|sm|ncc|gc]
                  [--bounds normal|large] [--tilt-kick-deg DEG] [--pixel-mm MM] [--mask MASK.png]
                  [--out POSE_OUT.json] [--overlay OUT.png] [--silhouette OUT.png] [--no-optimise] [--frame N]
                  [--invert] [--crop]
                  [--voxel-size-mm SX SY SZ] [--bone-kind fraction|ct] [--threshold X]

This module reads and writes the files (through :mod:`fluo_register.inputs`) and draws the pictures;
the registration itself is :class:`fluo_register.optimise.Registrar` and the rendering
:func:`fluo_register.render.render`, which take arrays and transforms.

Exit status: 0 done; 1 the registration ran and failed (its reason is printed and written to ``--out``);
2 an input is missing or wrong (the message names the file and the field).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from fluo_register.inputs import InputError

__all__ = ["build_parser", "main", "overlay_image"]

#: Outline colours (RGB): the registered / rendered pose, and the start pose.
COLOUR_RESULT = (0, 230, 0)
COLOUR_START = (255, 0, 255)

_EPILOG = """\
inputs:
  IMAGE     DICOM file or folder (--frame N picks the frame, default 0), TIFF, PNG or JPEG. Its size
            must be the camera's: a different size is an error naming both (never rescaled).
  --bone    NIfTI, DICOM series folder, multi-page TIFF stack (one page per slice; --voxel-size-mm is
            then required: columns, rows, slice spacing) or a closed STL/PLY/OBJ mesh. A mask or
            bone-fraction volume (values in [0, 1]) needs nothing more; a CT needs --bone-kind ct and
            --threshold (the value below which a voxel is not bone, in the file's units).
  --camera  a fluo calibration file (`fluo calibrate`, YAML) or an Autoscoper/XMALab MayaCam 2.0 file.
  --start   pose JSON with a 4x4 "T_cam_from_bone" (mm, thesis camera frame of this camera) or
            "T_world_from_bone" (the camera file's lab frame: MoCap for a calibration file, the XMALab
            lab frame for a MayaCam file); when both are present T_world_from_bone is used, so a pose
            found in one view can be rendered in another. The --out JSON is a valid --start.

metric scale:
  The metrics' pixel lengths (blur, edge-distance truncation, chain lengths) were tuned on 1.28 mm
  detector pixels at the thesis' ~1.3x magnification (about 1 mm per pixel at the bone) and are
  rescaled for other pixels (fluo_register.metrics.MetricConfig.for_pixel_mm). A fluo calibration file
  records its pixel spacing; a MayaCam file does not, so the size is taken that gives the same
  millimetres per pixel at the bone: pixel_mm = 1.3 * depth / f, with the depth of the model's rotation
  centre at the start pose, rounded to two significant digits (the wrist: 0.22 mm). --pixel-mm
  overrides either.

intensity:
  The registration expects bone darker than soft tissue, as an X-ray is normally displayed. DICOM
  MONOCHROME1 and TIFF WhiteIsZero files are inverted automatically (max - value); our fluoroscopy
  (MONOCHROME2) and the Autoscoper radiographs (uint8, bone dark on a white background) are used as
  stored. --invert inverts once more, for a file that stores bone brighter without saying so.

outputs:
  --out         pose JSON: T_cam_from_bone, T_world_from_bone (+ world_frame), an informative pose6,
                the start pose, and under "registration" the metric, bounds, score, evaluations, time,
                bound hits and quality flag.
  --overlay     PNG: the image with the result's outline in green and the start's in magenta
                (--no-optimise: the given pose in green). --crop keeps only the bone's surroundings.
  --silhouette  PNG, 0/255, the image's size: pixels where the renderer's soft silhouette
                1 - exp(-path / 2 mm) reaches 1/2 (path length >= 1.39 mm of bone).

exit status: 0 done, 1 registration failed (reason printed and in --out), 2 bad input.

examples:
  # look at a pose (no search): overlay and silhouette of the start pose in a phantom frame
  fluo register runs/ph/s1/fluoro --frame 0 --bone runs/ph/s1/bone/femur.nii.gz \\
      --camera runs/ph/s1_box/calibration.yaml --start pose.json --no-optimise \\
      --overlay look.png --silhouette look_mask.png
  # register the wrist's radius CT (Autoscoper sample data) to one radiograph
  fluo register ../shared/data/xray/wrist/xr_rad_uln_cam01_UND.0099.tif \\
      --bone ../shared/data/xray/wrist_volumes/rad_dcm_cropped.tif --voxel-size-mm 0.39625 0.39625 0.625 \\
      --bone-kind ct --threshold 1024 --camera ../shared/data/xray/calibration/xr_calib_wrist_cam01.txt \\
      --start tests/register/data/wrist_radius_start.json --pixel-mm 0.22 --out radius.json \\
      --overlay radius.png --crop
  # look at that result in a second camera of the same lab (its T_world_from_bone is used)
  fluo register cam02_0099.tif --bone ... --camera cam02.txt --start radius.json --no-optimise \\
      --overlay cam02_look.png

See docs/registration.md."""


def _kick_arg(text: str) -> float:
    """``--tilt-kick-deg``: an angle in [0, 30] degrees."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of degrees: {text!r}") from None
    if not 0.0 <= v <= 30.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 30] degrees, got {v:g}")
    return v


def _metric_arg(text: str) -> str:
    """``--metric``: one of the metrics or a sum (:func:`fluo_register.metrics.parse_metric`)."""
    from fluo_register.metrics import parse_metric

    try:
        parse_metric(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def build_parser(prog: str = "fluo register") -> argparse.ArgumentParser:
    from fluo_register.optimise import RegisterConfig  # its defaults are the CLI's

    p = argparse.ArgumentParser(
        prog=prog, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Register a bone model (CT, mask or mesh) to one radiograph from a start pose, or render "
                    "a pose (--no-optimise) to look at it in any calibrated camera.",
        epilog=_EPILOG,
    )
    p.add_argument("image", help="radiograph: DICOM file/folder, TIFF, PNG or JPEG")
    p.add_argument("--bone", required=True, help="bone model: NIfTI, DICOM folder, TIFF stack or mesh")
    p.add_argument("--camera", required=True, help="fluo calibration .yaml or MayaCam .txt")
    p.add_argument("--start", required=True, help="start pose JSON (T_cam_from_bone or T_world_from_bone)")
    p.add_argument("--metric", type=_metric_arg, default=RegisterConfig.metric, metavar="METRIC",
                   help=f"similarity metric: ned, wems, sm, ncc, gc (gradient correlation) or a sum of different "
                        f"ones such as ncc+ned "
                        f"(default {RegisterConfig.metric}; sm needs --mask)")
    p.add_argument("--bounds", choices=("normal", "large"), default="normal",
                   help="search range about the start (thesis Table 2.2; default normal)")
    p.add_argument("--tilt-kick-deg", type=_kick_arg, default=RegisterConfig.tilt_kick_deg, metavar="DEG",
                   help="after the search, search four more times from its result tilted by DEG each way out of "
                        "the image plane, and keep the best (5x the time; the wrist case in "
                        "docs/registration.md uses 3; default 0: one search)")
    p.add_argument("--pixel-mm", type=float, default=None,
                   help="detector pixel size (mm) the metric's pixel lengths are scaled for (default: the "
                        "calibration file's pixel spacing; for a MayaCam file 1.3 x depth / f at the start)")
    p.add_argument("--mask", default=None, help="bone segmentation of the image (PNG/TIFF, non-zero = bone)")
    p.add_argument("--out", default=None, help="write the pose JSON here")
    p.add_argument("--overlay", default=None, help="write the overlay PNG here")
    p.add_argument("--silhouette", default=None, help="write the binary silhouette PNG here")
    p.add_argument("--no-optimise", action="store_true", help="render the start pose only (no search)")
    p.add_argument("--frame", type=int, default=0, help="frame position in a DICOM series (default 0)")
    p.add_argument("--invert", action="store_true",
                   help="invert the image after the automatic rule (bone stored brighter)")
    p.add_argument("--crop", action="store_true", help="crop the overlay to the bone and its surroundings")
    p.add_argument("--voxel-size-mm", type=float, nargs=3, metavar=("SX", "SY", "SZ"), default=None,
                   help="voxel size of a TIFF stack: columns, rows, slice spacing (mm)")
    p.add_argument("--bone-kind", choices=("fraction", "ct"), default=None,
                   help="fraction: mask / bone fraction (default for values in [0, 1]); ct: attenuation "
                        "max(value - threshold, 0) / 1000")
    p.add_argument("--threshold", type=float, default=None,
                   help="bone threshold in the volume's units (fraction: default 0; ct: default 150)")
    return p


# ------------------------------------------------------------------------------------------- pictures
def overlay_image(pixels: np.ndarray, outlines: list[tuple[np.ndarray, tuple[int, int, int]]], *,
                  crop: tuple[slice, slice] | None = None, legend: str = "") -> np.ndarray:
    """The image in grey (:func:`fluo_register.overlay.display_mono8`) with coloured outlines.

    Parameters
    ----------
    pixels : ndarray, shape (H, W)
        The radiograph as registered (bone darker).
    outlines : list of (ndarray of bool (H, W), (r, g, b))
        Outline pixels, drawn in order (later ones on top).
    crop : (slice, slice), optional
        Part of the image to show; the display stretch is then taken from that part, so a small bone
        in a large bright field keeps its contrast.
    legend : str
        One line of text drawn at the top-left.

    Returns
    -------
    ndarray, shape (h, w, 3), uint8
        RGB, ``(H, W)`` or the crop's size.
    """
    from fluo_register.overlay import display_mono8

    crop = crop or (slice(None), slice(None))
    grey = display_mono8(pixels[crop])
    rgb = np.repeat(grey[..., None], 3, axis=2)
    for m, colour in outlines:
        rgb[m[crop]] = colour
    if legend:
        import cv2

        w = rgb.shape[1]
        scale = max(0.35, min(w, 1200) / 1500.0)
        thick = max(1, round(scale * 2))
        (tw, th), base = cv2.getTextSize(legend, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        pad = max(2, th // 3)
        rgb[: th + base + 2 * pad, : min(tw + 2 * pad, w)] = 0
        cv2.putText(rgb, legend, (pad, th + pad), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick,
                    cv2.LINE_AA)
    return rgb


def _write_png(path: str | Path, image: np.ndarray) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(image)).save(path)
    return path


def _crop_roi(boxes: list[tuple[int, int, int, int]], shape: tuple[int, int]) -> tuple[slice, slice]:
    """Union of the pixel boxes ``(row0, row1, col0, col1)``, grown by 15 % of its size (at least
    20 px), clipped to the image."""
    r0 = min(b[0] for b in boxes)
    r1 = max(b[1] for b in boxes)
    c0 = min(b[2] for b in boxes)
    c1 = max(b[3] for b in boxes)
    m = max(20, int(0.15 * max(r1 - r0, c1 - c0)))
    return slice(max(r0 - m, 0), min(r1 + m, shape[0])), slice(max(c0 - m, 0), min(c1 + m, shape[1]))


# ------------------------------------------------------------------------------------------------ run
#: Magnification (source-to-image over source-to-bone) of the geometry the metric defaults were tuned on.
_REFERENCE_MAGNIFICATION = 1.3


def _metric_pixel_mm(given: float | None, camera, model, T_start) -> float:
    """Detector pixel size for :meth:`MetricConfig.for_pixel_mm` (``--help``, "metric scale")."""
    if given is not None:
        if not given > 0:
            raise InputError(camera.path, None, f"--pixel-mm must be a positive number of mm, got {given}")
        return float(given)
    if camera.pixel_spacing_mm is not None:
        return float(np.mean(camera.pixel_spacing_mm))
    depth_mm = float((T_start.R @ model.centre_mm + T_start.t_mm)[1])
    # two significant digits: starts a few mm apart get the same metric, so their costs compare
    return float(f"{_REFERENCE_MAGNIFICATION * depth_mm / float(camera.intrinsics.fx_px):.2g}")


def _fmt(T) -> str:
    t = T.t_mm
    return f"t = ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) mm, rotation {T.rotation_angle_deg():.2f} deg"


def _run(args: argparse.Namespace) -> int:
    from fluo_register.inputs import (
        POSE_FORMAT,
        pose_to_json,
        read_bone_model,
        read_camera,
        read_mask,
        read_radiograph,
        read_start_pose,
        write_json,
    )
    from fluo_register.overlay import outline, silhouette_mask
    from fluo_register.render import project_bounds

    t_all = time.perf_counter()
    camera = read_camera(args.camera)
    intr = camera.intrinsics
    image = read_radiograph(args.image, frame=args.frame, invert=args.invert)
    if image.shape != (intr.height_px, intr.width_px):
        raise InputError(args.image, None,
                         f"the image is {image.shape[1]}x{image.shape[0]} px (width x height) but the camera "
                         f"{camera.path} is {intr.width_px}x{intr.height_px}; give the image the camera was "
                         f"calibrated for (images are never rescaled)")
    mask = read_mask(args.mask, image.shape) if args.mask else None
    from fluo_register.metrics import parse_metric

    if "sm" in parse_metric(args.metric) and mask is None and not args.no_optimise:
        raise InputError(args.image, None, "--metric sm compares with a bone segmentation: give --mask")
    start = read_start_pose(args.start, camera)
    model, volume = read_bone_model(args.bone, kind=args.bone_kind, threshold=args.threshold,
                                    voxel_size_mm=args.voxel_size_mm)
    T_start = start.T_cam_from_bone
    box_start = project_bounds(model, T_start, intr)
    if box_start is None:
        raise InputError(args.start, start.source_field,
                         f"at this pose the bone projects outside the {intr.width_px}x{intr.height_px} image "
                         f"of {camera.path} (or lies behind the source): {_fmt(T_start)}")
    info = {
        "tool": "fluo register",
        "image": {"path": str(image.path), "frame": image.frame, "width_px": image.shape[1],
                  "height_px": image.shape[0], "storage": image.storage, "inverted": image.inverted},
        "bone": {"path": str(Path(args.bone)), "kind": args.bone_kind or "fraction", "threshold": args.threshold,
                 "voxel_size_mm": args.voxel_size_mm, "shape": list(volume.shape),
                 "spacing_mm": volume.spacing_mm.tolist(), "n_voxels": model.n_voxels,
                 "rotation_centre_bone_mm": model.centre_mm.tolist()},
        "start": {"path": str(start.path), "field": start.source_field,
                  "T_cam_from_bone": T_start.as_matrix().tolist()},
    }
    result = None
    if args.no_optimise:
        T_out = T_start
        info["registration"] = {"optimised": False}
        print(f"rendering {model.source} at the start pose ({start.source_field}): {_fmt(T_start)}")
    else:
        from fluo_register.metrics import MetricConfig
        from fluo_register.optimise import RegisterConfig, Registrar

        pixel_mm = _metric_pixel_mm(args.pixel_mm, camera, model, T_start)
        registrar = Registrar(model, intr, RegisterConfig(metric=args.metric, bounds=args.bounds,
                                                              tilt_kick_deg=args.tilt_kick_deg))
        fixed = registrar.prepare(image.pixels, mask=mask, metric_config=MetricConfig.for_pixel_mm(pixel_mm))
        result = registrar.register(image.pixels, T_start, mask=mask, fixed=fixed)
        summary = {k: v for k, v in result.as_dict().items() if not k.startswith(("T_", "pose6"))}
        info["registration"] = {"optimised": True, "bounds": args.bounds, "metric_pixel_mm": pixel_mm, **summary}
        if not result.ok or result.T_cam_from_bone is None:
            print(f"registration failed: {result.reason or 'no reason given'} ({result.n_evals} evaluations, "
                  f"{result.time_s:.1f} s)", file=sys.stderr)
            if args.out:
                write_json(args.out, {"format": POSE_FORMAT, "units": "mm", "camera": str(camera.path), **info})
            return 1
        T_out = result.T_cam_from_bone
        dt, dr = T_out.distance_to(T_start)
        bound_txt = f"; on bound: {', '.join(result.on_bound)}" if result.on_bound else ""
        print(f"registered ({args.metric}, {args.bounds} bounds): {_fmt(T_out)}; moved {dt:.2f} mm, "
              f"{dr:.2f} deg from the start; score {result.score:.4f}, {result.n_evals} evaluations, "
              f"{result.time_s:.1f} s; quality {result.quality}{bound_txt}")
    if args.silhouette or args.overlay or args.out:
        t0 = time.perf_counter()
        sil = silhouette_mask(model, T_out, intr)
        info["silhouette_px"] = int(sil.sum())
        info["render_s"] = time.perf_counter() - t0
    if args.silhouette:
        _write_png(args.silhouette, sil.astype(np.uint8) * 255)
        print(f"silhouette: {args.silhouette} ({int(sil.sum())} px)")
    if args.overlay:
        width = max(1, round(min(image.shape) / 700))
        boxes = [box_start]
        lines = []
        if result is not None:
            lines.append((outline(silhouette_mask(model, T_start, intr), width_px=width), COLOUR_START))
            legend = f"green: registered ({args.metric}, cost {result.score:.3f}); magenta: start"
            box_out = project_bounds(model, T_out, intr)
            boxes += [box_out] if box_out is not None else []
        else:
            legend = "green: the pose as given (--no-optimise)"
        lines.append((outline(sil, width_px=width), COLOUR_RESULT))
        crop = _crop_roi(boxes, image.shape) if args.crop else None
        _write_png(args.overlay, overlay_image(image.pixels, lines, crop=crop, legend=legend))
        print(f"overlay: {args.overlay}")
    if args.out:
        info["total_s"] = time.perf_counter() - t_all
        write_json(args.out, pose_to_json(T_out, camera, **info))
        print(f"pose: {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``fluo register``: see the module docstring and ``--help``."""
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except NotImplementedError:
        raise
    except (ValueError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        print(f"fluo register: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
