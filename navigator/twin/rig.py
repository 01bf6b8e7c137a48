"""The digital twin rig: simulated controller + wire mechanics + fluoroscopy renderer.

It is a robot (the in-repo grblHAL simulator behind a pty, driven by the same serial driver
as real hardware) and a frame source (frames rendered from the tools' simulated shapes).
The mechanics read the simulator's true motor positions; the navigator only ever sees the
driver's reports and the rendered frames. The ground truth travels in `Frame.meta["truth"]`
for logging and analysis, never into the controller.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from navigator.imaging.sources import Frame, FrameSource
from navigator.robot.base import AXES, AxisPositions


@dataclass(frozen=True)
class TwinSettings:
    """How the twin behaves: loss set of calibration/twin.toml, image noise, speed."""

    losses: str = "realistic"       # "perfect" | "realistic" (sets in calibration/twin.toml)
    noise: str | float = "medium"   # photon noise level of calibration/carm.toml [render]
    roadmap: bool = False
    seed: int = 0
    speedup: float = 50.0           # simulated controller runs this much faster than real time
    bits: int = 8
    fps: float = 15.0               # frame rate of the simulated C-arm (sets the twin's clock)


class DigitalTwin:
    """Owns the simulated robot and renders frames of the tools where the motors put them.

    entry_point / entry_direction (mm / unit): where the tools enter, as the planner's start;
    pre_insert_mm: tool length already inserted at axis position 0 (start point -> start node).
    """

    def __init__(self, anatomy, carm, entry_point, entry_direction, pre_insert_mm: float,
                 settings: TwinSettings = TwinSettings(), robot_config=None):
        from navigator.imaging.render import FluoroRenderer
        from navigator.robot.base import open_robot
        from navigator.twin.mechanics import WireMechanics
        from navigator.twin.params import load_twin_params

        self.settings = settings
        self.params = load_twin_params(settings.losses)
        self.mechanics = WireMechanics(anatomy, self.params, entry_point, entry_direction)
        self.renderer = FluoroRenderer(anatomy, carm)
        self.carm = carm
        self.pre_insert_mm = float(pre_insert_mm)
        self.robot = open_robot("sim", robot_config, speedup=settings.speedup)
        self._axes: tuple | None = None
        self._shapes = None
        self._frame = 0
        self.sim_time = 0.0

    def now(self) -> float:
        """The twin's clock (s): advances one frame period per rendered frame, so a run's
        decisions do not depend on how fast this machine renders and segments."""
        return self.sim_time

    def tool_axes(self) -> AxisPositions:
        """What the motors did (simulator truth), with the pre-inserted length added."""
        m = self.robot.machine_positions()
        return m.replace(guidewire_insertion_mm=m.guidewire_insertion_mm + self.pre_insert_mm,
                         catheter_insertion_mm=m.catheter_insertion_mm + self.pre_insert_mm)

    def shapes(self):
        """ToolShapes at the motors' current positions (solved again only when they moved)."""
        axes = self.tool_axes()
        key = tuple(round(getattr(axes, a), 6) for a in AXES)
        if key != self._axes:
            self._shapes = self.mechanics.update(axes)
            self._axes = key
        return self._shapes

    def render(self):
        """(image, truth dict) of the current tool shapes."""
        sh = self.shapes()
        g, c = self.params.guidewire, self.params.catheter
        img, truth = self.renderer.render(sh.guidewire, sh.catheter, g.radius_mm, c.radius_mm,
                                          roadmap=self.settings.roadmap, noise=self.settings.noise,
                                          seed=self.settings.seed * 100_003 + self._frame,
                                          bits=self.settings.bits)
        self._frame += 1
        return img, {
            "guidewire": sh.guidewire, "catheter": sh.catheter,
            "guidewire_tip": sh.guidewire_tip, "catheter_tip": sh.catheter_tip,
            "tip_px": truth.tip_px, "centerline_px": truth.centerline_px,
            "tip_axes": sh.tip_axes,
        }

    def render_sample(self, seed: int = 999_983):
        """A frame of the tools as they are, rendered with its own noise seed (the twin's
        frame sequence is left untouched): for warming up perception."""
        sh = self.shapes()
        g, c = self.params.guidewire, self.params.catheter
        img, _truth = self.renderer.render(sh.guidewire, sh.catheter, g.radius_mm, c.radius_mm,
                                           roadmap=self.settings.roadmap,
                                           noise=self.settings.noise, seed=seed,
                                           bits=self.settings.bits)
        return img

    def source(self) -> "TwinSource":
        return TwinSource(self)

    def close(self) -> None:
        """Close the driver (it stops the simulated controller)."""
        self.robot.close()


class TwinSource(FrameSource):
    """Frame source over the twin: every read renders the tools where the motors are now."""

    spec = "sim"
    live = True  # stamped on the twin's clock, which the loop runs on

    def __init__(self, twin: DigitalTwin):
        self.twin = twin
        self.index = 0

    def read(self, timeout_s: float = 1.0) -> Frame:
        image, truth = self.twin.render()
        self.twin.sim_time += 1.0 / self.twin.settings.fps
        frame = Frame(timestamp=self.twin.sim_time, image=image,
                      meta={"index": self.index, "truth": truth, "source": "sim",
                            "arrival": time.monotonic()})
        self.index += 1
        return frame


def truth_json(truth: dict) -> dict:
    """The ground truth as JSON-able lists (mm, px)."""
    out = {}
    for k, v in truth.items():
        out[k] = np.asarray(v).round(4).tolist() if isinstance(v, np.ndarray) else v
    return out
