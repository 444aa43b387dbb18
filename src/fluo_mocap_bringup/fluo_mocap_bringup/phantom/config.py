"""One typed configuration for a phantom session (filled by the CLI or by tests)."""

from __future__ import annotations

from dataclasses import dataclass, fields

__all__ = ["DETECTOR_COLS", "DETECTOR_PIXEL_MM", "DETECTOR_ROWS", "DIFFICULTIES", "PRESETS", "PhantomConfig"]

#: The thesis detector: 1296 columns x 1328 rows at 0.32 mm.
DETECTOR_COLS = 1296
DETECTOR_ROWS = 1328
DETECTOR_PIXEL_MM = 0.32

DIFFICULTIES = ("easy", "realistic", "thesis")

#: What each ``--difficulty`` sets (an option given explicitly wins). Sources: PHANTOM-FACTS.md.
#:
#: * ``femur``: ``mesh`` = the TLEM2 femur (procedural where the shared data is absent);
#: * ``model_error_mm``: RMS surface error of the bone model handed to the pipeline;
#: * ``volume_tilt_deg``: SD of the femur's tilt in the scanner (the shaft is not on a volume axis);
#: * ``sta_mm``: peak-to-peak of the thigh STA (LTHI); ``sta_rigid``: the thigh cluster also moves as
#:   a rigid body (translation 0.8 x sta_mm, rotation 0.4 deg/mm x sta_mm, peak-to-peak; Ancillao 2021);
#: * ``thigh_tilt_deg``: the thigh's soft tissue leans forwards going up (a conical thigh), so the
#:   anterior thigh markers' line is not parallel to the femoral shaft;
#: * ``knee_axis_sd_mm``: palpation error of KNE/KNM along the epicondylar axis (per subject);
#:   ``placement_sd_mm``: placement error of the other markers across the skin (thigh markers twice it);
#:   ``skin_lateral_mm`` / ``skin_medial_mm``: soft tissue over the epicondyles;
#: * ``exposure_ms``: exposure window (motion blur; 0 = one instant);
#: * ``both_legs``, ``clutter`` (cables), ``intensifier`` (circular field, vignetting),
#:   ``auto_exposure`` (brightness changes between frames), ``principal_offset_mm`` (detector mm).
PRESETS = {
    "easy": dict(
        femur="procedural", model_error_mm=0.0, volume_tilt_deg=0.0, sta_mm=15.0, sta_rigid=False,
        knee_axis_sd_mm=0.0, placement_sd_mm=4.0, thigh_tilt_deg=0.0,
        skin_lateral_mm=6.0, skin_medial_mm=6.0, exposure_ms=0.0,
        both_legs=False, clutter=False, intensifier=False, auto_exposure=False, principal_offset_mm=0.0),
    "realistic": dict(
        femur="mesh", model_error_mm=0.5, volume_tilt_deg=3.0, sta_mm=15.0, sta_rigid=True,
        knee_axis_sd_mm=3.0, placement_sd_mm=4.0, thigh_tilt_deg=4.0,
        skin_lateral_mm=5.0, skin_medial_mm=9.0, exposure_ms=6.0,
        both_legs=True, clutter=True, intensifier=True, auto_exposure=True, principal_offset_mm=1.5),
    "thesis": dict(
        femur="mesh", model_error_mm=1.0, volume_tilt_deg=5.0, sta_mm=25.0, sta_rigid=True,
        knee_axis_sd_mm=6.0, placement_sd_mm=7.0, thigh_tilt_deg=10.0,
        skin_lateral_mm=5.0, skin_medial_mm=14.0, exposure_ms=8.0,
        both_legs=True, clutter=True, intensifier=True, auto_exposure=True, principal_offset_mm=3.0),
}


@dataclass(frozen=True)
class PhantomConfig:
    """Every option of ``fluo phantom`` with its default (units in the names).

    See ``fluo phantom --help`` for what each one does.
    """

    kind: str = "walk"
    difficulty: str = "realistic"
    seconds: float = 4.0
    seed: int = 0
    view: str = "lateral"
    sid_mm: float | None = None  # nominal; None -> 1400 lateral / 2000 ap
    source_distance_mm: float | None = None  # source to aim point; None -> 1100 lateral / 1750 ap
    scale: float = 1.0
    leg: str = "left"
    ideal_markers: bool = False
    femur_mesh: str | None = None  # a whole right femur mesh; None: the shared TLEM2 mesh where present
    # None: the difficulty preset's value (PRESETS)
    femur: str | None = None  # "mesh" or "procedural"
    sta_mm: float | None = None
    sta_rigid: bool | None = None
    model_error_mm: float | None = None
    volume_tilt_deg: float | None = None
    knee_axis_sd_mm: float | None = None
    thigh_tilt_deg: float | None = None
    placement_sd_mm: float | None = None
    skin_lateral_mm: float | None = None
    skin_medial_mm: float | None = None
    exposure_ms: float | None = None
    both_legs: bool | None = None
    clutter: bool | None = None
    intensifier: bool | None = None
    auto_exposure: bool | None = None
    principal_offset_mm: float | None = None
    drop_pulses: float = 0  # < 1: fraction of the exposures; >= 1: a count (see count_of)
    extra_pulses: float = 0
    drop_frames: float = 0
    clock_offset_ms: float = 37.5
    clock_drift_ppm: float = 40.0
    pulse_jitter_ms: float = 0.2
    pulse_latency_ms: float = 0.5
    sid_error_pct: float = 0.0
    box_depth_mm: float = 50.0
    mocap_rate_hz: float = 100.0
    analog_rate_hz: float = 2000.0
    fluoro_rate_hz: float = 15.0
    marker_noise_mm: float = 0.3
    supersample: int = 1
    voxel_mm: float = 0.8
    noise: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        def bad(name, msg):
            raise ValueError(f"phantom option {name}: {msg}")

        if self.difficulty not in DIFFICULTIES:
            bad("--difficulty", f"must be easy, realistic or thesis; got {self.difficulty!r}")
        for name, value in PRESETS[self.difficulty].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if self.ideal_markers:  # the thesis cubes are exact only for a femur whose shaft is the volume's z
            for name, value in (("femur", "procedural"), ("model_error_mm", 0.0), ("volume_tilt_deg", 0.0)):
                object.__setattr__(self, name, value)
        if self.femur not in ("mesh", "procedural"):
            bad("--femur", f"must be mesh or procedural; got {self.femur!r}")
        if self.kind not in ("walk", "box", "pendulum"):
            bad("--kind", f"must be walk, box or pendulum; got {self.kind!r}")
        if self.view not in ("lateral", "ap"):
            bad("--view", f"must be lateral or ap; got {self.view!r}")
        if self.leg not in ("left", "right"):
            bad("--leg", f"must be left or right; got {self.leg!r}")
        if not 0.5 <= self.seconds <= 120:
            bad("--seconds", f"must be within 0.5-120 s; got {self.seconds}")
        if not 0.05 <= self.scale <= 1.0:
            bad("--scale", f"must be within 0.05-1 (1 = 1296x1328 at 0.32 mm); got {self.scale}")
        if self.sid_mm is not None and not 500 <= self.sid_mm <= 3000:
            bad("--sid-mm", f"must be within 500-3000 mm; got {self.sid_mm}")
        for name in ("drop_pulses", "extra_pulses", "drop_frames"):
            v = getattr(self, name)
            if v < 0 or (v >= 1 and v != int(v)):
                bad("--" + name.replace("_", "-"), f"must be a fraction below 1 or a whole count; got {v}")
        if self.sta_mm < 0:
            bad("--sta-mm", "must be >= 0")
        if not 0 <= self.model_error_mm <= 5:
            bad("--model-error-mm", f"must be within 0-5 mm; got {self.model_error_mm}")
        if not 0 <= self.exposure_ms <= 20:
            bad("--exposure-ms", f"must be within 0-20 ms; got {self.exposure_ms}")
        if abs(self.sid_error_pct) > 20:
            bad("--sid-error-pct", "must be within +-20 %")
        if self.box_depth_mm < 10 or self.box_depth_mm > 300:
            bad("--box-depth-mm", "must be within 10-300 mm")
        if self.supersample < 1 or self.supersample > 4:
            bad("--supersample", "must be 1-4")
        ratio = self.analog_rate_hz / self.mocap_rate_hz
        if abs(ratio - round(ratio)) > 1e-9:
            bad("analog_rate_hz", "must be an integer multiple of the MoCap rate")

    def as_dict(self) -> dict:
        """Every option with the value in effect (presets applied), for truth.json."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def side(self) -> int:
        return -1 if self.leg == "left" else 1

    @property
    def prefix(self) -> str:
        return "L" if self.leg == "left" else "R"

    @property
    def width_px(self) -> int:
        return round(DETECTOR_COLS * self.scale)

    @property
    def height_px(self) -> int:
        return round(DETECTOR_ROWS * self.scale)

    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        """(row, column) spacing of the stored (binned) image."""
        return (DETECTOR_PIXEL_MM * DETECTOR_ROWS / self.height_px, DETECTOR_PIXEL_MM * DETECTOR_COLS / self.width_px)


def count_of(p: float, n: int) -> int:
    """How many of ``n`` items a ``--drop-*`` / ``--extra-*`` value means: ``p < 1`` is a fraction
    (rounded, at least one when ``p > 0``), ``p >= 1`` a count."""
    if p <= 0:
        return 0
    if p < 1:
        return max(1, round(p * n))
    return int(p)
