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
        self._anatomy = anatomy
        self._planes: dict = {}  # CArm -> [FluoroRenderer, frames rendered]: other planes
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

    def _draw(self, renderer, seed: int):
        """(image, RenderTruth, ToolShapes): the current tool shapes drawn by `renderer`."""
        sh = self.shapes()
        g, c = self.params.guidewire, self.params.catheter
        img, truth = renderer.render(sh.guidewire, sh.catheter, g.radius_mm, c.radius_mm,
                                     roadmap=self.settings.roadmap, noise=self.settings.noise,
                                     seed=seed, bits=self.settings.bits)
        return img, truth, sh

    def render(self):
        """(image, truth dict) of the current tool shapes."""
        img, truth, sh = self._draw(self.renderer, self.settings.seed * 100_003 + self._frame)
        self._frame += 1
        return img, {
            "guidewire": sh.guidewire, "catheter": sh.catheter,
            "guidewire_tip": sh.guidewire_tip, "catheter_tip": sh.catheter_tip,
            "tip_px": truth.tip_px, "centerline_px": truth.centerline_px,
            "tip_axes": sh.tip_axes,
        }

    def render_plane(self, carm):
        """(image, truth dict) of the current tool shapes seen by another imaging plane
        `carm` (a biplane's second plane: the twin's clock and its main plane's frame
        sequence are left untouched)."""
        plane = self._plane(carm)
        img, truth, sh = self._draw(plane[0], self.settings.seed * 100_003 + 7_000_001 + plane[1])
        plane[1] += 1
        return img, {"guidewire_tip": sh.guidewire_tip, "tip_px": truth.tip_px}

    def render_sample(self, seed: int = 999_983):
        """A frame of the tools as they are, rendered with its own noise seed (the twin's
        frame sequence is left untouched): for warming up perception."""
        return self._draw(self.renderer, seed)[0]

    def source(self) -> "TwinSource":
        return TwinSource(self)

    def plane(self, carm) -> "TwinPlane":
        """A second imaging plane of the twin, `carm` (see `render_plane`); its static
        image (the lumen's path lengths, about 60 ms) is built now, not in the loop."""
        self._plane(carm)[0].scene(self.settings.roadmap)
        return TwinPlane(self, carm)

    def _plane(self, carm) -> list:
        """[FluoroRenderer, frames rendered] of the imaging plane `carm`."""
        if carm not in self._planes:
            from navigator.imaging.render import FluoroRenderer

            self._planes[carm] = [FluoroRenderer(self._anatomy, carm), 0]
        return self._planes[carm]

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


class TwinPlane(FrameSource):
    """Frame source over another imaging plane of the twin (a biplane's second plane): a
    read renders the tools as they are now, seen by `carm`, on the twin's clock unchanged."""

    spec = "sim-plane"
    live = True

    def __init__(self, twin: DigitalTwin, carm):
        self.twin, self.carm = twin, carm
        self.index = 0

    def read(self, timeout_s: float = 1.0) -> Frame:
        image, truth = self.twin.render_plane(self.carm)
        frame = Frame(timestamp=self.twin.sim_time, image=image,
                      meta={"index": self.index, "truth": truth, "source": self.spec})
        self.index += 1
        return frame


def truth_json(truth: dict) -> dict:
    """The ground truth as JSON-able lists (mm, px)."""
    out = {}
    for k, v in truth.items():
        out[k] = np.asarray(v).round(4).tolist() if isinstance(v, np.ndarray) else v
    return out
