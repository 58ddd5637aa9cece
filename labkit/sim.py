"""The simulated laboratory's physics: rig, scene, motion, and image formation.

Pure functions and small dataclasses; :mod:`labkit.synth` does the I/O.  Frames:

* ``M``: the motion-capture world (Motive's, Y up), metres.  The turntable spins about +Y.
* ``cad``: the mock-up's CAD frame; ``body``: the Jason1 rigid body; ``rig``: the CameraRig
  rigid body; ``cam``: the visible camera (OpenCV); ``lwir``: the thermal camera;
  ``board``: the calibration target (OpenCV object-point frame: first inner corner at the
  origin, x along columns, y along rows, z into the board).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh

from labkit import geometry as geo
from labkit.camera import Camera
from labkit.errors import LabkitError
from labkit.render import look_at

# ---------------------------------------------------------------------------------------------
# Presets
# ---------------------------------------------------------------------------------------------
CITY_SEQUENCES = {  # name: (guidance, initial distance m, final distance m, revolutions, s)
    "00": ("fixed", 3.8, 3.8, 2.0, 120.0),
    "01": ("fixed", 1.1, 1.1, 2.0, 120.0),
    "02": ("translation", 3.8, 1.1, 0.5, 30.0),
    "03": ("translation", 3.8, 2.0, 0.5, 30.0),
}
SPIN_RATE = np.radians(6.0)  # rad/s, the City dataset's turntable


@dataclass(frozen=True)
class Preset:
    """Sizes of a simulated capture.  scale: image resolution factor; duration_scale: the
    fraction of each sequence's length that is simulated (1.0 = the paper's), capped at
    max_seconds; supersample: the sequence images' default supersampling factor."""

    name: str
    scale: float
    rate_hz: float
    duration_scale: float
    calib_seconds: float
    rgb_size: tuple[int, int] = (744, 490)
    lwir_size: tuple[int, int] = (640, 512)
    mocap_hz: float = 120.0
    max_seconds: float = float("inf")
    supersample: int = 1


PRESETS = {
    "city": Preset("city", 1.0, 10.0, 1.0, 120.0),
    "mini": Preset("mini", 0.5, 10.0, 0.1, 8.0, max_seconds=4.0),
    # make demo: the city sequences at full length, half resolution and 5 Hz, with
    # antialiased sequence images (cheap at this size, and closer to a real sensor).
    "demo": Preset("demo", 0.5, 5.0, 1.0, 120.0, supersample=2),
}


def sequence_plan(preset: Preset) -> dict[str, tuple[str, float, float, float, float]]:
    """Per sequence (guidance, d0, d1, revolutions, duration) under the preset.  A shortened
    sequence keeps its distances and spin rate (so its revolutions shrink with it)."""
    plan = {}
    for name, (g, d0, d1, rev, length) in CITY_SEQUENCES.items():
        dur = min(length * preset.duration_scale, preset.max_seconds)
        plan[name] = (g, d0, d1, rev * dur / length, dur)
    return plan


# ---------------------------------------------------------------------------------------------
# The rig (drawn per dataset)
# ---------------------------------------------------------------------------------------------
@dataclass
class Rig:
    """The true rig.  Cameras; T_lwir_rgb (4, 4); lwir_lag (s) thermal minus visible
    exposure; jitter (s) per-frame std of either exposure time; time_offset (s) and
    time_drift (dimensionless), t_mocap = (1 + time_drift) t_cam + time_offset in every
    capture; T_rig_cam, T_body_cad (4, 4); rig markers (cam frame)."""

    rgb: Camera
    lwir: Camera
    T_lwir_rgb: np.ndarray
    lwir_lag: float
    jitter: float
    time_offset: float
    rig_markers_cam: np.ndarray
    T_rig_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_body_cad: np.ndarray = field(default_factory=lambda: np.eye(4))
    time_drift: float = 0.0


def _scaled_camera(size, scale, fx, cx_off, cy_off, dist) -> Camera:
    W, H = round(size[0] * scale), round(size[1] * scale)
    f = fx * scale
    K = [[f, 0, (W - 1) / 2 + cx_off * scale], [0, f * 1.0015, (H - 1) / 2 + cy_off * scale],
         [0, 0, 1]]
    return Camera(W, H, K, dist)


def draw_rig(preset: Preset, rng: np.random.Generator) -> Rig:
    """Draw a plausible visible-thermal rig: focal lengths within a few %, small principal
    point offsets and distortion, 4-6 cm baseline, 0.3-1.5 deg relative rotation."""
    rgb = _scaled_camera(preset.rgb_size, preset.scale, 820 * rng.uniform(0.98, 1.02),
                         rng.uniform(-4, 4), rng.uniform(-4, 4),
                         [-0.22 + rng.normal(0, 0.02), 0.12 + rng.normal(0, 0.02),
                          rng.normal(0, 5e-4), rng.normal(0, 5e-4), -0.03])
    lwir = _scaled_camera(preset.lwir_size, preset.scale, 700 * rng.uniform(0.98, 1.02),
                          rng.uniform(-5, 5), rng.uniform(-5, 5),
                          [-0.30 + rng.normal(0, 0.02), 0.15 + rng.normal(0, 0.02),
                           rng.normal(0, 5e-4), rng.normal(0, 5e-4), -0.05])
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(0.3, 1.5))
    R = geo.axis_angle_to_matrix(axis / np.linalg.norm(axis) * angle)
    centre = np.array([rng.uniform(0.04, 0.06), rng.normal(0, 0.003), rng.normal(0, 0.003)])
    T_lwir_rgb = geo.make_transform(R, -R @ centre)
    markers = np.array([[-0.18, -0.09, -0.08], [0.20, -0.10, -0.05],
                        [0.05, -0.12, 0.16], [-0.10, -0.08, 0.21]])
    return Rig(rgb, lwir, T_lwir_rgb, lwir_lag=rng.uniform(0.010, 0.030), jitter=0.002,
               time_offset=rng.uniform(0.02, 0.08), rig_markers_cam=markers)


def body_frame(markers_world: np.ndarray) -> np.ndarray:
    """T_M_body of a rigid body as Motive defines it at creation: origin at the marker
    centroid, axes aligned with the world's."""
    return geo.make_transform(np.eye(3), markers_world.mean(0))


# ---------------------------------------------------------------------------------------------
# Motion
# ---------------------------------------------------------------------------------------------
TARGET_BASE = np.array([0.0, 1.0, 0.0])      # CAD origin (bus base) on the turntable, M frame
TARGET_AIM = np.array([0.0, 1.3, 0.0])       # where the rig points, M frame
R_M_CAD0 = geo.axis_angle_to_matrix(np.array([-np.pi / 2, 0.0, 0.0]))  # cad z -> M y


def T_M_cad(t: np.ndarray, spin0: float) -> np.ndarray:
    """(N, 4, 4) mock-up pose on the turntable at times t (s, true time), spin about +Y."""
    ang = spin0 + SPIN_RATE * np.asarray(t, np.float64)
    R = geo.axis_angle_to_matrix(np.stack([np.zeros_like(ang), ang, np.zeros_like(ang)], -1))
    return geo.make_transform(R @ R_M_CAD0, TARGET_BASE)


def T_M_cam_approach(t: np.ndarray, d0: float, d1: float, duration: float,
                     azimuth: float) -> np.ndarray:
    """(N, 4, 4) visible-camera pose: on a horizontal straight line towards the target, from
    range d0 to d1 over ``duration`` (constant range when d0 == d1), looking at the bus."""
    u = np.clip(np.asarray(t, np.float64) / max(duration, 1e-9), 0.0, 1.0)
    d = d0 + (d1 - d0) * u
    direction = np.array([np.sin(azimuth), 0.0, np.cos(azimuth)])
    out = np.empty((len(u), 4, 4))
    for i, di in enumerate(d):
        eye = TARGET_AIM + di * direction + np.array([0.0, 0.05, 0.0])
        out[i] = geo.invert_transform(look_at(eye, TARGET_AIM, up=(0.0, 1.0, 0.0)))
    return out


def lighting_schedule(n: int, eclipse_from: float) -> np.ndarray:
    """(n,) bool: frame i is lit by the floodlight on the target (sunlight) when
    i < floor(n * eclipse_from); the rest is eclipse (floodlight on a wall)."""
    return np.arange(n) < int(n * eclipse_from)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration target in the object-point frame of :class:`calib.targets.Target`.

    kind 'chessboard': cols x rows inner corners, square (m) the square size.  kind
    'acircles': OpenCV's asymmetric circle grid, cols circles per row x rows, square (m) the
    spacing (rows ``square`` apart, circles of a row ``2 square`` apart, odd rows offset by
    one), dark discs of diameter ``0.7 square``.  margin (m): light border around the
    pattern.
    """

    kind: str = "chessboard"
    cols: int = 9
    rows: int = 6
    square: float = 0.06
    margin: float = 0.04

    @classmethod
    def default(cls, kind: str) -> BoardSpec:
        """The simulator's target of each kind: a 9x6 chessboard of 6 cm squares, or a 4x11
        asymmetric circle grid of 5 cm spacing (both about 0.5 m across)."""
        if kind == "chessboard":
            return cls()
        if kind == "acircles":
            return cls("acircles", 4, 11, 0.05)
        raise LabkitError(f"--board must be chessboard or acircles, got {kind!r}")

    def target(self):
        from calib.targets import Target

        return Target(self.kind, self.cols, self.rows, self.square)

    def object_points(self) -> np.ndarray:
        """(N, 3) float64 target points in the board frame (m), OpenCV's order."""
        return self.target().object_points().astype(np.float64)

    def pattern_extent(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) m: the printed pattern (outer squares, or circles with a spacing
        of clearance) in the board frame."""
        p, s = self.object_points(), self.square
        return p[:, 0].min() - s, p[:, 1].min() - s, p[:, 0].max() + s, p[:, 1].max() + s

    def markers(self) -> np.ndarray:
        """(4, 3) mocap marker positions on the board's border (board frame, m); one corner
        offset so the rigid body is not symmetric."""
        x0, y0, x1, y1 = self.pattern_extent()
        h = self.margin / 2
        x0, y0, x1, y1 = x0 - h, y0 - h, x1 + h, y1 + h
        return np.array([[x0, y0, -0.01], [x1, y0, -0.01], [x1, y1, -0.01],
                         [x0 + 0.12, y1, -0.01]])

    def mesh_parts(self) -> dict[str, trimesh.Trimesh]:
        """'dark' (squares or discs) and 'light' (squares and border) meshes, board frame,
        pattern surface at z = 0, the board behind it (z > 0)."""
        s, m = self.square, self.margin
        dark, light = [], []
        if self.kind == "chessboard":
            for j in range(-1, self.rows):
                for i in range(-1, self.cols):
                    box = trimesh.creation.box((s, s, 0.004))
                    box.apply_translation([(i + 0.5) * s, (j + 0.5) * s, 0.002])
                    (dark if (i + j) % 2 == 0 else light).append(box)
        else:
            for x, y, _ in self.object_points():
                disc = trimesh.creation.cylinder(radius=0.35 * s, height=0.004, sections=48)
                disc.apply_translation([x, y, 0.002])
                dark.append(disc)
        x0, y0, x1, y1 = self.pattern_extent()
        border = trimesh.creation.box((x1 - x0 + 2 * m, y1 - y0 + 2 * m, 0.004))
        border.apply_translation([(x0 + x1) / 2, (y0 + y1) / 2, 0.0025])
        light.append(border)
        return {"dark": trimesh.util.concatenate(dark), "light": trimesh.util.concatenate(light)}


def board_motion(t: np.ndarray, T_M_cam: np.ndarray, board: BoardSpec, camera: Camera,
                 rng: np.random.Generator) -> np.ndarray:
    """(N, 4, 4) T_M_board of a target moved by hand in front of a static camera: smooth
    random 6-DoF motion (sums of slow sinusoids) the way calibration guides ask for it:
    held so that its pattern fills about 60 % of ``camera``'s view (0.9 m +- 0.2 m for the
    9x6 chessboard in the visible camera), tilted up to ~45 deg, swept so that its corners
    reach the image borders."""
    t = np.asarray(t, np.float64)

    def wave(amp):
        f = rng.uniform(0.04, 0.25, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        w = rng.uniform(0.5, 1.0, 3)
        return amp * (w[None] * np.sin(2 * np.pi * f[None] * t[:, None] + ph[None])).sum(1) \
            / w.sum()

    # Only perspective separates the principal point from a rotation of the camera, so the
    # views that carry it are close and tilted: with the board 1.25 m +- 0.35 m away and
    # the same tilts, the visible principal point's standard deviation is 1.6 times wider
    # (0.26 instead of 0.16 px for 0.14 px corner noise, 60 s at 10 Hz).  The sweeps take
    # the board to the image borders, which distortion needs, and out of the view at their
    # ends; half the frames show the whole board.
    pts = board.object_points()
    view = np.array([camera.width / camera.K[0, 0], camera.height / camera.K[1, 1]])
    z0 = float(np.max(np.ptp(pts[:, :2], axis=0) / view)) / 0.6
    x, y = wave(0.28 * view[0] * z0), wave(0.28 * view[1] * z0)
    z = z0 + wave(0.22 * z0)
    rx, ry, rz = wave(np.radians(45)), wave(np.radians(45)), wave(np.radians(25))
    centre = pts.mean(0)
    out = np.empty((len(t), 4, 4))
    for i in range(len(t)):
        R = geo.axis_angle_to_matrix(np.array([rx[i], ry[i], rz[i]]))
        T_cam_board = geo.make_transform(R, np.array([x[i] * z[i] / z0, y[i] * z[i] / z0,
                                                      z[i]]) - R @ centre)
        out[i] = T_M_cam @ T_cam_board
    return out


def exposure_times(n: int, rate: float, rig: Rig, rng: np.random.Generator,
                   t0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera-clock exposure times (s) of n frames: software-triggered at ``rate`` with
    per-frame jitter; the thermal camera lags by rig.lwir_lag."""
    k = np.arange(n) / rate + t0
    t_rgb = k + rng.normal(0, rig.jitter, n)
    t_lwir = k + rig.lwir_lag + rng.normal(0, rig.jitter, n)
    return t_rgb, t_lwir


# ---------------------------------------------------------------------------------------------
# The laboratory room
# ---------------------------------------------------------------------------------------------
ROOM_PARTS = ("floor", "walls", "stand", "tripods", "lights")


def room_parts() -> dict[str, trimesh.Trimesh]:
    """The laboratory in the M frame: 8 x 3.2 x 8 m room, turntable stand, six mocap tripods
    with cameras, ceiling light panels, a few wall panels for texture."""
    floor = trimesh.creation.box((8.0, 0.02, 8.0))
    floor.apply_translation([0, -0.01, 0])
    walls = []
    for c, e in (([0, 1.6, -4], (8, 3.2, 0.05)), ([0, 1.6, 4], (8, 3.2, 0.05)),
                 ([-4, 1.6, 0], (0.05, 3.2, 8)), ([4, 1.6, 0], (0.05, 3.2, 8)),
                 ([0, 3.2, 0], (8, 0.05, 8))):
        b = trimesh.creation.box(e)
        b.apply_translation(c)
        walls.append(b)
    for c, e in (([-1.5, 1.4, -3.95], (1.2, 0.8, 0.02)), ([1.8, 1.0, -3.95], (0.6, 1.4, 0.02)),
                 ([-3.95, 1.2, 1.0], (0.02, 1.0, 1.5))):
        b = trimesh.creation.box(e)
        b.apply_translation(c)
        walls.append(b)
    stand = trimesh.creation.cylinder(radius=0.12, height=0.95, sections=24)
    stand.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    stand.apply_translation([0, 0.475, 0])
    plate = trimesh.creation.cylinder(radius=0.25, height=0.04, sections=32)
    plate.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    plate.apply_translation([0, 0.97, 0])
    tripods = []
    for k in range(6):
        a = k * np.pi / 3 + 0.3
        p = np.array([3.3 * np.cos(a), 0.0, 3.3 * np.sin(a)])
        pole = trimesh.creation.cylinder(radius=0.02, height=2.4, sections=8)
        pole.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        pole.apply_translation(p + [0, 1.2, 0])
        head = trimesh.creation.box((0.12, 0.1, 0.15))
        head.apply_translation(p + [0, 2.45, 0])
        tripods += [pole, head]
    lights = []
    for x in (-2.0, 2.0):
        for z in (-2.0, 2.0):
            b = trimesh.creation.box((1.0, 0.02, 0.5))
            b.apply_translation([x, 3.17, z])
            lights.append(b)
    cat = trimesh.util.concatenate
    return {"floor": floor, "walls": cat(walls), "stand": cat([stand, plate]),
            "tripods": cat(tripods), "lights": cat(lights)}


# ---------------------------------------------------------------------------------------------
# Appearance
# ---------------------------------------------------------------------------------------------
# Visible: (rgb, metallic, roughness[, emissive]).
VISIBLE_MATERIALS = {
    "mli": ((0.85, 0.66, 0.25), 0.85, 0.30),
    "radiator": ((0.90, 0.90, 0.88), 0.0, 0.50),
    "solar_cell": ((0.05, 0.07, 0.22), 0.70, 0.15),
    "array_frame": ((0.40, 0.40, 0.42), 0.3, 0.5),
    "antenna": ((0.85, 0.85, 0.85), 0.0, 0.6),
    "dish": ((0.92, 0.92, 0.90), 0.0, 0.5),
    "floor": ((0.30, 0.30, 0.32), 0.0, 0.9),
    "walls": ((0.55, 0.55, 0.58), 0.0, 0.95),
    "stand": ((0.10, 0.10, 0.10), 0.2, 0.6),
    "tripods": ((0.12, 0.12, 0.12), 0.3, 0.5),
    "lights": ((1.0, 1.0, 1.0), 0.0, 1.0, (0.9, 0.9, 0.85)),
    "dark": ((0.03, 0.03, 0.03), 0.0, 0.9),
    "light": ((0.92, 0.92, 0.92), 0.0, 0.9),
}
# Thermal: (temperature K, emissivity in 8-14 um).  Heated bus, arrays near room temperature,
# a heated calibration plate whose dark squares are high-emissivity paint on low-e aluminium.
ROOM_K = 293.0
THERMAL = {
    "mli": (318.0, 0.65), "radiator": (306.0, 0.85), "solar_cell": (296.0, 0.85),
    "array_frame": (295.0, 0.30), "antenna": (301.0, 0.90), "dish": (302.0, 0.90),
    "floor": (292.0, 0.95), "walls": (293.0, 0.95), "stand": (294.0, 0.90),
    "tripods": (297.0, 0.90), "lights": (312.0, 0.90),
    "dark": (318.0, 0.95), "light": (318.0, 0.15),
}


def planck_band_radiance(T: np.ndarray, lo_um: float = 8.0, hi_um: float = 14.0) -> np.ndarray:
    """In-band blackbody radiance (W m^-2 sr^-1) over [lo, hi] um at temperatures T (K)."""
    h, c, k = 6.62607015e-34, 2.99792458e8, 1.380649e-23
    lam = np.linspace(lo_um, hi_um, 241) * 1e-6
    T = np.asarray(T, np.float64)[..., None]
    spectral = 2 * h * c**2 / lam**5 / np.expm1(h * c / (lam * k * T))
    return np.trapezoid(spectral, lam, axis=-1)


@dataclass(frozen=True)
class ThermalSensor:
    """Counts = offset + responsivity * (L(T) - L(ROOM_K)) / dL/dT(ROOM_K), i.e. about
    ``counts_per_k`` counts per kelvin near room temperature; 14-bit."""

    counts_room: float = 6000.0
    counts_per_k: float = 60.0
    netd_k: float = 0.05
    blur_sigma_px: float = 1.1
    fpn_col: float = 4.0
    fpn_row: float = 3.0
    vignetting: float = 0.06
    drift_counts: float = 25.0
    drift_period_s: float = 90.0


@functools.lru_cache(maxsize=8)
def _radius2(height: int, width: int) -> np.ndarray:
    """(H, W) float32 squared distance from the image centre, 1 at the corners (cached: the
    vignetting of every frame of a camera uses the same grid)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xx - width / 2) ** 2 + (yy - height / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
    r2.setflags(write=False)
    return r2


def area_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor`` x ``factor`` blocks: a render at ``Camera.scaled(factor)`` becomes
    the sensor image, each pixel integrating the light over its area (edges antialiased,
    pixel centres kept)."""
    if factor == 1:
        return img
    h, w = img.shape[0] // factor, img.shape[1] // factor
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def thermal_image(part_map: np.ndarray, part_props: dict[int, tuple[float, float]],
                  sensor: ThermalSensor, fpn: tuple[np.ndarray, np.ndarray], t: float,
                  rng: np.random.Generator, supersample: int = 1) -> np.ndarray:
    """(H, W) uint16 14-bit counts from a (s H, s W) part-id map rendered at ``supersample``
    s times the sensor resolution.

    Radiance per sub-pixel = e B(T) + (1 - e) B(room) (low-emissivity parts reflect the
    room), integrated over each pixel; then optics blur, vignetting, temporal noise (NETD),
    row/column fixed-pattern noise and a slow offset drift.  part_props: id -> (T K,
    emissivity); ids not listed see the room.
    """
    lut_T = np.zeros(int(part_map.max()) + 1)
    lut_e = np.ones_like(lut_T)
    lut_T[:] = ROOM_K
    for pid, (T, e) in part_props.items():
        if pid < len(lut_T):
            lut_T[pid], lut_e[pid] = T, e
    B = planck_band_radiance(np.array([ROOM_K, ROOM_K + 1.0]))
    dB = B[1] - B[0]
    L_lut = lut_e * planck_band_radiance(lut_T) + (1 - lut_e) * B[0]
    radiance = area_downsample(L_lut.astype(np.float32)[part_map], supersample)
    counts = sensor.counts_room + sensor.counts_per_k * (radiance - B[0]) / dB
    counts = cv2.GaussianBlur(counts.astype(np.float32), (0, 0), sensor.blur_sigma_px)
    counts = counts * (1 - sensor.vignetting * _radius2(*counts.shape))
    counts += np.float32(sensor.netd_k * sensor.counts_per_k) * rng.standard_normal(
        counts.shape, dtype=np.float32)
    counts += fpn[0][None, :] + fpn[1][:, None]
    counts += sensor.drift_counts * np.sin(2 * np.pi * t / sensor.drift_period_s)
    return np.clip(np.round(counts), 0, 2**14 - 1).astype(np.uint16)


def visible_image(colour: np.ndarray, sunlight: bool, rng: np.random.Generator,
                  blur_sigma_px: float = 0.6) -> np.ndarray:
    """(H, W, 3) uint8 RGB sensor image from a rendered colour image: exposure (bright
    floodlight saturates glints; eclipse is dim), optics blur, vignetting, shot and read
    noise, 8-bit quantisation."""
    img = colour.astype(np.float32) * np.float32((1.35 if sunlight else 0.9) / 255.0)
    img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    img *= (1 - 0.25 * _radius2(*img.shape[:2]))[..., None]
    # Shot noise (variance proportional to the signal) and read noise in one draw.
    sigma = np.sqrt(np.maximum(img, 0) * np.float32(1 / 400.0) + np.float32(0.006**2))
    img += sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
