"""A manual turntable: the user turns the object by hand and confirms each angle.

For rigs without a motorised stage. :meth:`ManualTurntable.rotate_to` asks the
user (through ``prompt``) to turn the object to the next angle and blocks until
they confirm; the angle recorded is the one asked for, so mark the turntable
(e.g. every 30 degrees) and turn carefully: stitching checks each view's prior
and replaces a wrong one by global registration.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import numpy as np

from fringescan.devices.base import DeviceError, Setting, Turntable

Prompt = Callable[[float, float], bool]


def console_prompt(current_deg: float, target_deg: float) -> bool:
    """Ask on the terminal; True to go on, False to stop (typing ``q``).

    Raises
    ------
    DeviceError
        When there is no terminal to ask on (standard input is not interactive).
    """
    if not sys.stdin or not sys.stdin.isatty():
        raise DeviceError("the manual turntable needs a terminal to ask on (standard input is "
                          "not interactive); use the virtual turntable or pass a prompt")
    delta = target_deg - current_deg
    answer = input(f"Turn the object to {target_deg:g} deg ({delta:+g} deg from "
                   f"{current_deg:g} deg) and press Enter (q to stop): ")
    return answer.strip().lower() not in ("q", "quit")


class ManualTurntable(Turntable):
    """A turntable turned by hand; each move waits for the user to confirm.

    Parameters
    ----------
    axis_point, axis_direction : (3,) arrays
        The rotation axis in the camera frame (mm), from a turntable-axis
        calibration or the rig's design.
    prompt : callable, optional
        ``prompt(current_deg, target_deg) -> bool`` asks the user to turn the
        object and returns True once they confirm, False to stop the session;
        default :func:`console_prompt`. A GUI passes a dialog.

    Examples
    --------
    >>> asked = []
    >>> tt = ManualTurntable([0, 0, 1100], [0, -1, 0],
    ...                      prompt=lambda cur, tgt: asked.append((cur, tgt)) or True)
    >>> tt.open(); tt.rotate_to(30); tt.angle_deg, asked
    (30.0, [(0.0, 30.0)])
    """

    driver_name = "manual"
    summary = "a turntable turned by hand: each view waits for the user to confirm"
    settings = (
        Setting("settle_ms", "float", 0.0, range=(0.0, 60000.0), unit="ms",
                description="wait after the user confirms (let the object stop swaying)"),
    )

    def __init__(self, axis_point: np.ndarray = (0.0, 0.0, 1100.0),
                 axis_direction: np.ndarray = (0.0, -1.0, 0.0),
                 prompt: Prompt | None = None, settle_ms: float = 0.0) -> None:
        super().__init__(axis_point, axis_direction)
        self._prompt = console_prompt if prompt is None else prompt
        self.settle_ms = float(settle_ms)

    @classmethod
    def from_settings(cls, settings, context):
        return cls(prompt=getattr(context, "prompt", None), **settings)

    @classmethod
    def detect(cls):
        from fringescan.devices.base import DetectedDevice

        return [DetectedDevice("manual", "you, turning the object by hand")]

    def describe(self) -> dict:
        return {"driver": self.driver_name, "model": "manual turntable",
                "settle_ms": self.settle_ms}

    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _rotate_to(self, angle_deg: float) -> None:
        if not self._prompt(self.angle_deg, angle_deg):
            raise DeviceError(f"stopped by the user before turning to {angle_deg:g} deg")
