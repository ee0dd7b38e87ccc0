"""The ``[controller]`` section: the switched heating/cooling controller."""

from __future__ import annotations

from dataclasses import dataclass

from planner.config.keys import key

@dataclass(frozen=True)
class Controller:
    """The switched heating/cooling controller (planner run --closed-loop), docs/domain.md, "The switched controller"."""

    buffer_layers: int = key(100, "layers at the feed-forward power before the controller starts", 0, 100000)
    # w = 1, alpha = 0.3: the same tracking as w = 3, alpha = 0.5 with less than half the power
    # swing (docs/control-study.md, "The switched law's defaults"); the camera's ROI mean is
    # already quiet, so averaging layers only adds delay.
    window_layers: int = key(1, "w: ILT measurements in the moving average y_hat", 1, 1000)
    q_per_k2: float = key(1.0, "Q: weight of the tracking error", 0.0, None, lo_open=True)
    r_per_w2: float = key(1e-4, "R: weight of the power deviation from the feed-forward", 0.0, None)
    step: float = key(0.3, "alpha: step of the feedback-optimisation law", 0.0, 2.0, lo_open=True)
    # A camera that read nothing for this many layers in a row is lost, not faulty: five layers
    # is a minute or two of build, longer than any camera fault the retries ride out.
    camera_loss_layers: int = key(5, "layers in a row without a reading of a part before the camera counts as lost",
                                  1, 100000)
    on_camera_loss: str = key("stop", "then: 'stop' the run (resumable) or build on the 'plan' until it reads again; "
                                      "--on-camera-loss overrides", choices=("stop", "plan"))
