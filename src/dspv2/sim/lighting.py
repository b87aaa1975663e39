"""Scene lighting: the fixed lights of the original setting and the ``light`` variant's per-seed change
of lighting conditions (what a person changes in a lab: which lamp is on, where it is, its colour).

Every scene has a headlight (MuJoCo's light at each camera: a soft fill) and one main light:

- **original** (the training condition): a white directional ceiling light straight down, no shadows;
- **light variant**: the main light is a lamp (a spot light aimed at the robot, following it) whose
  direction, colour temperature and intensity are drawn per seed from :class:`LightVariation`, and
  it casts shadows (shadow map ``shadow_size`` px); the headlight fill is dimmed and tinted too.

The variant's lights are set on the compiled model at reset (:func:`apply_lighting`), so one compiled
model serves every seed; nothing else in the scene changes (the same seed gives the same layout as in
the original setting).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

MAIN_LIGHT = "main_light"


@dataclass(frozen=True)
class Lighting:
    """Light levels and colour of a scene.

    Args:
        headlight_ambient / headlight_diffuse: grey levels of the fill light at each camera.
        main_diffuse / main_ambient: grey levels of the main light.
        colour: RGB multiplier of every light (a colour temperature, see :func:`kelvin_to_rgb`).
        azimuth / elevation: where the main light comes from (rad; elevation above the horizon);
            None = a directional light straight down (the original ceiling light).
        shadows: the main light casts shadows.
    """

    headlight_ambient: float = 0.35
    headlight_diffuse: float = 0.45
    main_diffuse: float = 0.55
    main_ambient: float = 0.05
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    azimuth: float | None = None
    elevation: float | None = None
    shadows: bool = False

    @property
    def is_lamp(self) -> bool:
        return self.elevation is not None


@dataclass(frozen=True)
class LightVariation:
    """Ranges of the ``light`` variant (each drawn uniformly per seed).

    Args:
        elevation_deg: the lamp's elevation above the horizon, seen from the robot's start.
        azimuth_deg: its bearing in the world (any direction).
        distance: its distance from the robot's start (m), so the height is ``distance * sin(elev)``.
        kelvin: colour temperature, from warm incandescent to overcast daylight.
        main_diffuse: lamp intensity (the original ceiling light is 0.55).
        fill: headlight diffuse and ambient (the original is 0.45 / 0.35: room lights dimmed).
        shadow_size: shadow-map resolution (px).
        cutoff_deg: the lamp's cone half-angle.
    """

    elevation_deg: tuple[float, float] = (30.0, 70.0)
    azimuth_deg: tuple[float, float] = (-180.0, 180.0)
    distance: float = 3.5
    kelvin: tuple[float, float] = (2700.0, 6500.0)
    main_diffuse: tuple[float, float] = (0.35, 1.0)
    fill: tuple[float, float] = (0.08, 0.3)
    shadow_size: int = 512
    cutoff_deg: float = 35.0

    def sample(self, rng: np.random.Generator) -> Lighting:
        """One seed's lighting condition."""
        u = lambda lo_hi: float(rng.uniform(*lo_hi))  # noqa: E731
        elevation, azimuth = math.radians(u(self.elevation_deg)), math.radians(u(self.azimuth_deg))
        colour = kelvin_to_rgb(u(self.kelvin))
        fill = u(self.fill)
        return Lighting(
            headlight_ambient=fill,
            headlight_diffuse=fill,
            main_diffuse=u(self.main_diffuse),
            main_ambient=0.03,
            colour=colour,
            azimuth=azimuth,
            elevation=elevation,
            shadows=True,
        )


def kelvin_to_rgb(kelvin: float) -> tuple[float, float, float]:
    """RGB (max channel 1) of a black body at ``kelvin`` (1000-40000 K; Tanner Helland's fit of the
    CIE 1964 colour-matching data): 2700 K ~ (1, 0.65, 0.34) incandescent, 6500 K ~ (1, 0.99, 0.98)."""
    t = min(max(kelvin, 1000.0), 40000.0) / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * math.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    rgb = np.clip([r, g, b], 0.0, 255.0) / 255.0
    rgb = rgb / rgb.max()
    return float(rgb[0]), float(rgb[1]), float(rgb[2])


def lamp_position(lighting: Lighting, origin: np.ndarray, distance: float) -> np.ndarray:
    """World position of the variant's lamp, ``distance`` from ``origin`` (x, y) at its azimuth/elevation."""
    el, az = float(lighting.elevation), float(lighting.azimuth)
    return np.array(
        [
            origin[0] + distance * math.cos(el) * math.cos(az),
            origin[1] + distance * math.cos(el) * math.sin(az),
            distance * math.sin(el),
        ]
    )


def apply_lighting(model: mujoco.MjModel, lighting: Lighting, lamp_pos: np.ndarray | None = None) -> None:
    """Set the compiled model's headlight and main light (rendering reads them from the model)."""
    c = np.asarray(lighting.colour, dtype=np.float64)
    head = model.vis.headlight
    head.ambient[:] = lighting.headlight_ambient * c
    head.diffuse[:] = lighting.headlight_diffuse * c
    i = model.light(MAIN_LIGHT).id
    model.light_diffuse[i] = lighting.main_diffuse * c
    model.light_ambient[i] = lighting.main_ambient * c
    model.light_castshadow[i] = bool(lighting.shadows)
    if lamp_pos is not None:
        model.light_pos[i] = lamp_pos
