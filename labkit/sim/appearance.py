"""How the simulated laboratory looks to each camera: materials, temperatures, the lighting
schedule, and the visible and thermal sensors' image formation."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from labkit.render.scene import area_downsample


def lighting_schedule(n: int, eclipse_from: float) -> np.ndarray:
    """(n,) bool: frame i is lit by the floodlight on the target (sunlight) when
    i < floor(n * eclipse_from); the rest is eclipse (floodlight on a wall)."""
    return np.arange(n) < int(n * eclipse_from)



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
# A material the simulator does not know (a lab's own CAD) is a painted, high-emissivity
# surface; its temperature steps with the part's id so that neighbouring parts stay apart
# in the thermal image, as a heated mock-up's do.
UNKNOWN_EMISSIVITY = 0.85


def thermal_properties(material: str, part_id: int) -> tuple[float, float]:
    """(temperature K, emissivity) of a part: THERMAL's for the simulator's materials, else
    300-316 K by ``part_id`` at UNKNOWN_EMISSIVITY."""
    return THERMAL.get(material, (300.0 + 4.0 * (part_id % 5), UNKNOWN_EMISSIVITY))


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


def thermal_image(part_maps: np.ndarray, weights: np.ndarray,
                  part_props: dict[int, tuple[float, float]], sensor: ThermalSensor,
                  fpn: tuple[np.ndarray, np.ndarray], t: float, rng: np.random.Generator,
                  supersample: int = 1) -> np.ndarray:
    """(H, W) uint16 14-bit counts from (K, s H, s W) part-id maps of K instants, rendered
    at ``supersample`` s times the sensor resolution, whose radiance the sensor integrates
    with ``weights`` (K,) (a microbolometer's time response; K = 1, weight 1: one instant).

    Radiance per sub-pixel = e B(T) + (1 - e) B(room) (low-emissivity parts reflect the
    room), integrated over each pixel; then optics blur, vignetting, temporal noise (NETD),
    row/column fixed-pattern noise and a slow offset drift.  part_props: id -> (T K,
    emissivity); ids not listed see the room.
    """
    lut_T = np.zeros(int(part_maps.max()) + 1)
    lut_e = np.ones_like(lut_T)
    lut_T[:] = ROOM_K
    for pid, (T, e) in part_props.items():
        if pid < len(lut_T):
            lut_T[pid], lut_e[pid] = T, e
    B = planck_band_radiance(np.array([ROOM_K, ROOM_K + 1.0]))
    dB = B[1] - B[0]
    L_lut = lut_e * planck_band_radiance(lut_T) + (1 - lut_e) * B[0]
    L_lut = L_lut.astype(np.float32)
    radiance = sum(np.float32(w) * area_downsample(L_lut[m], supersample)
                   for w, m in zip(weights, part_maps, strict=True))
    counts = sensor.counts_room + sensor.counts_per_k * (radiance - B[0]) / dB
    counts = cv2.GaussianBlur(counts.astype(np.float32), (0, 0), sensor.blur_sigma_px)
    counts = counts * (1 - sensor.vignetting * _radius2(*counts.shape))
    counts += np.float32(sensor.netd_k * sensor.counts_per_k) * rng.standard_normal(
        counts.shape, dtype=np.float32)
    counts += fpn[0][None, :] + fpn[1][:, None]
    counts += sensor.drift_counts * np.sin(2 * np.pi * t / sensor.drift_period_s)
    return np.clip(np.round(counts), 0, 2**14 - 1).astype(np.uint16)


def agc_8bit(counts: np.ndarray, low_pct: float = 1.0, high_pct: float = 99.0) -> np.ndarray:
    """(H, W) uint8 from raw counts by a per-frame linear automatic gain control: the
    ``low_pct``-``high_pct`` percentile span stretched over 0-255, as a thermal camera's
    8-bit video output does (the mapping changes from frame to frame with the scene)."""
    lo, hi = np.percentile(counts, [low_pct, high_pct])
    scaled = (counts.astype(np.float32) - lo) * np.float32(255.0 / max(hi - lo, 1.0))
    return np.clip(np.round(scaled), 0, 255).astype(np.uint8)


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
