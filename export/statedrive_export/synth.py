"""Generated CARLA100-format episodes: a drive to replay without CARLA.

Owns ``statedrive-export synth``: a deterministic (per seed) drive along a
road with signalised intersections, rendered with PIL at 800 × 600 from a
pinhole camera (focal 400 px, 1.6 m high, horizon at row 300), and a
measurement trace from a simple autopilot driving a point-mass vehicle model.
Counts and seeds are bounded: 1 to `MAX_FRAMES` frames, seeds 0 to
`config.MAX_SEED`.

- Road: one lane each way, 7 m wide, with dashed centre and solid edge lines
  that move with the distance travelled; its curvature follows the
  intersections' commands (a left or right turn after the junction).
- Traffic lights: one per intersection, every ``LIGHT_SPACING`` m, on the
  right of the road, cycling green 9 s → yellow 2 s → red 9 s with a per-light
  phase. The autopilot stops before the line on red (and on yellow when it
  can; once it has decided to stop it stays stopped until green), with the CARLA speed factor ``stop_traffic_lights`` = 0 while it is
  held, 1 otherwise. No pedestrians or other vehicles: their factors are 1.
- Vehicle: a = 3.5·throttle − 7·brake − 0.02·v (m/s²), 10 frames a second;
  throttle/brake from a proportional speed controller to 8 m/s (or to the
  stopping profile), steer from the road's curvature with small noise.
- ``directions``: 2 (follow lane), switching to the intersection's command
  (3, 4 or 5) in the 25 m before a junction and until 10 m after it.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .config import MAX_SEED
from .episode import EpisodeWriter, Measurement
from .errors import EpisodeError, one_line

WIDTH, HEIGHT = 800, 600
FOCAL = 400.0
CAMERA_HEIGHT = 1.6
HORIZON = 300.0
DT = 0.1
CRUISE = 8.0
LIGHT_SPACING = 70.0
ROAD_HALF = 3.5
GREEN, YELLOW, RED = 9.0, 2.0, 9.0
CYCLE = GREEN + YELLOW + RED
#: The longest episode generated (about 3 hours at 10 frames a second).
MAX_FRAMES = 100_000


@dataclass
class Light:
    """A traffic light at distance ``at`` along the route, with its command."""

    at: float
    phase: float
    command: int  # 3 left, 4 right, 5 straight

    def state(self, t: float) -> str:
        c = (t + self.phase) % CYCLE
        return "green" if c < GREEN else "yellow" if c < GREEN + YELLOW else "red"


class Drive:
    """The simulated world: route, lights, vehicle state."""

    def __init__(self, seed: int, frames: int) -> None:
        self.rng = np.random.default_rng(seed)
        horizon_m = frames * DT * CRUISE + 200.0
        self.lights = [
            Light(at=30.0 + i * LIGHT_SPACING, phase=float(self.rng.uniform(0, CYCLE)), command=int(self.rng.choice([3, 4, 5])))
            for i in range(int(horizon_m // LIGHT_SPACING) + 1)
        ]
        self.s = 0.0  # distance travelled
        self.v = 0.0
        self.t = 0.0
        self.lateral = 0.0
        self.holding_for: Light | None = None  # the light the autopilot has decided to stop for

    def curvature(self, s: float) -> float:
        """Road curvature (1/m) at route distance s: a gentle turn after each junction."""
        for light in self.lights:
            d = s - light.at
            if 5.0 < d < 35.0 and light.command != 5:
                sign = 1.0 if light.command == 4 else -1.0
                return sign * 0.012 * math.sin(math.pi * (d - 5.0) / 30.0)
        return 0.0

    def next_light(self) -> Light | None:
        for light in self.lights:
            if light.at - self.s > -2.0:
                return light
        return None

    def step(self) -> Measurement:
        light = self.next_light()
        dist = light.at - self.s - 3.0 if light else math.inf  # stop line 3 m before the light
        state = light.state(self.t) if light else "green"
        if light is not self.holding_for:
            self.holding_for = None
        if light and 0.0 <= dist < 35.0 and self.holding_for is None:
            if state == "red" or (state == "yellow" and dist > self.v**2 / (2 * 3.0) + 1.0):
                self.holding_for = light
        if self.holding_for is not None and state == "green":
            self.holding_for = None
        must_stop = self.holding_for is not None
        target = min(CRUISE, math.sqrt(2 * 2.0 * max(dist - 0.5, 0.0))) if must_stop else CRUISE
        err = target - self.v
        u = 0.35 * err + 0.03 * self.v
        throttle = float(np.clip(u, 0.0, 0.75)) if u > 0 else 0.0
        brake = float(np.clip(-u, 0.0, 1.0)) if u < -0.05 else 0.0
        if must_stop and target < 0.1 and self.v < 0.5:
            throttle, brake = 0.0, 1.0
        kappa = self.curvature(self.s + 4.0)
        steer = float(np.clip(kappa * 2.9 / math.radians(70) + self.rng.normal(0, 0.01) - 0.05 * self.lateral, -1, 1))
        command = 2
        for lt in self.lights:
            if -25.0 < self.s - lt.at < 10.0:
                command = lt.command
                break
        m = Measurement(
            steer=round(steer, 6),
            throttle=round(throttle, 6),
            brake=round(brake, 6),
            speed=round(self.v, 6),
            directions=command,
            stop_pedestrian=1.0,
            stop_vehicle=1.0,
            stop_traffic_lights=0.0 if must_stop else 1.0,
        )
        # Integrate the vehicle for the next frame.
        a = 3.5 * throttle - 7.0 * brake - 0.02 * self.v
        self.v = max(0.0, self.v + a * DT)
        self.s += self.v * DT
        self.lateral += (steer * math.radians(70) / 2.9 - self.curvature(self.s)) * self.v * DT * 0.5
        self.t += DT
        return m


def _project(x: float, z: float) -> tuple[float, float]:
    return WIDTH / 2 + FOCAL * x / z, HORIZON + FOCAL * CAMERA_HEIGHT / z


def render(drive: Drive) -> np.ndarray:
    """The camera image of the current world state, uint8 [600, 800, 3]."""
    im = Image.new("RGB", (WIDTH, HEIGHT), (135, 176, 222))
    draw = ImageDraw.Draw(im)
    for y in range(0, int(HORIZON), 20):  # sky gradient
        shade = int(40 * y / HORIZON)
        draw.rectangle([0, y, WIDTH, y + 20], fill=(120 + shade, 165 + shade // 2, 222))
    draw.rectangle([0, HORIZON, WIDTH, HEIGHT], fill=(92, 128, 70))

    # Road centre's lateral offset at each distance ahead: the curvature
    # integrated twice along the route (small angles), in 0.5 m steps.
    offsets = [-drive.lateral]
    heading = 0.0
    for i in range(300):
        heading += drive.curvature(drive.s + 0.5 * i) * 0.5
        offsets.append(offsets[-1] + heading * 0.5)

    def centre(z: float) -> float:
        return offsets[min(int(z / 0.5), len(offsets) - 1)]

    zs = [1.5 * (1.08**i) for i in range(60) if 1.5 * (1.08**i) < 150]
    for z0, z1 in zip(zs, zs[1:]):
        c0, c1 = centre(z0), centre(z1)
        quad = [_project(c0 - ROAD_HALF, z0), _project(c0 + ROAD_HALF, z0), _project(c1 + ROAD_HALF, z1), _project(c1 - ROAD_HALF, z1)]
        draw.polygon(quad, fill=(72, 72, 76))
        for edge in (-ROAD_HALF + 0.2, ROAD_HALF - 0.2):
            line = [
                _project(c0 + edge - 0.08, z0),
                _project(c0 + edge + 0.08, z0),
                _project(c1 + edge + 0.08, z1),
                _project(c1 + edge - 0.08, z1),
            ]
            draw.polygon(line, fill=(235, 235, 235))
        if ((drive.s + z0) % 6.0) < 3.0:  # dashed centre line moving with the car
            line = [_project(c0 - 0.08, z0), _project(c0 + 0.08, z0), _project(c1 + 0.08, z1), _project(c1 - 0.08, z1)]
            draw.polygon(line, fill=(240, 210, 60))
    for light in drive.lights:
        z = light.at - drive.s
        if not 3.0 < z < 120.0:
            continue
        x = centre(z) + ROAD_HALF + 1.0
        u, v_ground = _project(x, z)
        k = FOCAL / z  # pixels per metre at that distance
        pole_top = v_ground - 4.2 * k
        draw.rectangle([u - 0.08 * k, pole_top, u + 0.08 * k, v_ground], fill=(40, 40, 40))
        box = [u - 0.3 * k, pole_top - 1.0 * k, u + 0.3 * k, pole_top]
        draw.rectangle(box, fill=(20, 20, 20))
        lit = light.state(drive.t)
        for j, (name, on) in enumerate((("red", (255, 40, 30)), ("yellow", (255, 200, 0)), ("green", (40, 230, 70)))):
            cy = pole_top - (0.83 - 0.33 * j) * k
            r = 0.12 * k
            draw.ellipse([u - r, cy - r, u + r, cy + r], fill=on if lit == name else (60, 60, 60))
        # Stop line across the road, 3 m before the light.
        zl = z - 3.0
        if zl > 1.5:
            cl = centre(zl)
            draw.polygon(
                [
                    _project(cl - ROAD_HALF, zl),
                    _project(cl + ROAD_HALF, zl),
                    _project(cl + ROAD_HALF, zl + 0.4),
                    _project(cl - ROAD_HALF, zl + 0.4),
                ],
                fill=(245, 245, 245),
            )
    return np.asarray(im, dtype=np.uint8)


def synthesize(out: Path, frames: int, seed: int) -> int:
    """Write a generated episode of ``frames`` frames into ``out``; returns the count.

    The episode is written into a temporary folder and moved into place at the
    end, so an interrupted run leaves nothing at ``out``.
    """
    if not 1 <= frames <= MAX_FRAMES:
        raise EpisodeError(f"--frames: {frames} is outside 1..{MAX_FRAMES}")
    if not 0 <= seed <= MAX_SEED:
        raise EpisodeError(f"--seed: {seed} is outside 0..{MAX_SEED}")
    out = Path(out)
    if out.exists():
        raise EpisodeError(f"{out}: exists; refusing to overwrite an episode")
    try:
        return _synthesize(out, frames, seed)
    except OSError as e:
        raise EpisodeError(f"{out}: cannot write the episode ({one_line(e)})") from None


def _synthesize(out: Path, frames: int, seed: int) -> int:
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        writer = EpisodeWriter(
            tmp,
            {
                "generator": "statedrive-export synth",
                "seed": seed,
                "frames": frames,
                "fps": 1.0 / DT,
                "camera": {"name": "CentralRGB", "width": WIDTH, "height": HEIGHT, "focal_px": FOCAL},
                "town": "synthetic",
            },
        )
        drive = Drive(seed, frames)
        for _ in range(frames):
            stamp = round(drive.t * 1000.0)
            image = render(drive)
            writer.write(image, drive.step(), {"game_timestamp": stamp, "noise": False})
        if out.exists():
            raise EpisodeError(f"{out}: exists; refusing to overwrite an episode")
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return frames
