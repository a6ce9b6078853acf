"""An example third-party fringescan node (see ``pyproject.toml`` for the entry point).

A node is a declared, thin adapter: typed ports, parameters with units and
ranges, and a ``run`` that calls one function (here a one-line numpy
expression, kept in :func:`relative_modulation_mask` so it can be tested alone).
"""

from __future__ import annotations

import numpy as np

from fringescan.plugins.graph import Node, Param, Port
from fringescan.processing.progress import check_cancelled


def relative_modulation_mask(modulation: np.ndarray, fraction: float) -> np.ndarray:
    """Pixels whose modulation is at least ``fraction`` of the image's largest.

    Examples
    --------
    >>> relative_modulation_mask(np.array([[1.0, 5.0], [10.0, np.nan]]), 0.4).tolist()
    [[False, True], [True, False]]
    """
    modulation = np.asarray(modulation, dtype=np.float64)
    if modulation.ndim != 2:
        raise ValueError(f"modulation must be (H, W), got shape {modulation.shape}")
    if not np.any(np.isfinite(modulation)):
        return np.zeros(modulation.shape, dtype=bool)
    peak = np.nanmax(modulation)
    with np.errstate(invalid="ignore"):
        return np.isfinite(modulation) & (modulation >= fraction * peak)


class RelativeModulationMask(Node):
    """Mask of pixels with modulation above a fraction of the maximum."""

    type_name = "example.relative_modulation_mask"
    version = 1
    category = "example"
    description = "Valid pixels: modulation >= fraction x the largest modulation."
    inputs = (Port("modulation", "modulation", "fringe modulation, counts"),)
    outputs = (Port("mask", "mask", "True where the modulation is high enough"),)
    params = (
        Param("fraction", "float", 0.1, range=(0.0, 1.0), unit="",
              description="threshold relative to the largest modulation"),
    )

    def run(self, inputs: dict, params: dict, progress) -> dict:
        check_cancelled(progress)
        return {"mask": relative_modulation_mask(inputs["modulation"], params["fraction"])}
