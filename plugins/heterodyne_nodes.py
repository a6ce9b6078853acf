"""Graph node of multi-frequency heterodyne unwrapping (``unwrap.heterodyne``).

A thin adapter around :func:`fringescan.processing.heterodyne.unwrap_heterodyne`,
with the ports of ``unwrap.temporal`` so it takes that node's place in a graph
(after ``phase.phase_set``, before ``geometry.projector_coordinate``) for
protocols of close periods such as ``heterodyne-3f``. Registered through the
``fringescan.nodes`` entry point ``heterodyne = fringescan.plugins.heterodyne_nodes:NODES``.
"""

from __future__ import annotations

import numpy as np

from fringescan.plugins.graph import Node, Param, Port
from fringescan.processing.progress import Progress

__all__ = ["NODES", "HeterodyneUnwrapNode"]


class HeterodyneUnwrapNode(Node):
    """Absolute phase of the finest of several close periods, through their beat phases."""

    type_name = "unwrap.heterodyne"
    version = 1
    category = "unwrap"
    description = ("Heterodyne unwrapping: beats of close periods (phi_1 - phi_2, equivalent "
                   "period P1 P2 / |P2 - P1|) chained until one spans the projector, then "
                   "temporal unwrapping down the chain; refuses periods that cannot unwrap "
                   "the extent.")
    inputs = (Port("phase_set", "phase_set", "wrapped phases of the close periods"),)
    outputs = (
        Port("absolute_phase", "absolute_phase", "absolute phase of the finest period"),
        Port("mask", "mask", "valid and unambiguous pixels"),
        Port("quality", "report", "the beat chain, its noise amplification and the "
                                  "ambiguous fringe orders (per step and in all)"),
    )
    params = (
        Param("extent_px", "float", None, range=(1.0, 1.0e6), unit="px", optional=True,
              description="projector extent along the fringe axis (the coarsest beat must "
                          "cover it); default: the session's projector size"),
        Param("eps", "float", None, range=(0.0, float(np.pi)), unit="rad", optional=True,
              description="3 sigma phase error of one wrapped map (Eq. 3.23): checked against "
                          "the chain's noise amplification and sets the ambiguity margins; "
                          "default: margin pi/4, no check"),
    )

    def run(self, inputs: dict, params: dict, progress: Progress) -> dict:
        from fringescan.plugins.builtin import _ambiguity_quality, _extent
        from fringescan.processing.heterodyne import unwrap_heterodyne

        ps = inputs["phase_set"]
        mask = ps.get("valid")
        extent, source = _extent(params, ps, self.node_id)
        try:
            r = unwrap_heterodyne(ps["wrapped"], ps["periods_px"], extent_px=extent,
                                  eps=params["eps"], mask=mask)
        except ValueError as exc:
            raise ValueError(f"{exc} (projector extent {extent:g} px from {source}; if that is "
                             f"not the projector's size along the fringes, set it: --set "
                             f"{self.node_id or 'NODE'}.extent_px=SIZE)") from None
        ok = np.isfinite(r.unwrapped_phase) & ~r.ambiguous
        if mask is not None:
            ok &= np.asarray(mask, bool)
        finest = r.plan.chain[-1].period_px
        quality = _ambiguity_quality(r.ambiguous, mask, extent, source)
        quality.update({"beat_chain_px": [b.period_px for b in r.plan.chain],
                        "residual_gains": list(r.plan.residual_gains),
                        "max_eps_rad": r.plan.max_eps,
                        "ambiguous_per_step": list(r.step_ambiguous),
                        "plan": r.plan.describe()})
        progress.update(1.0, r.plan.describe())
        return {"absolute_phase": {"phase": np.where(ok, r.unwrapped_phase, np.nan),
                                   "period_px": float(finest), "axis": ps["axis"]},
                "mask": ok, "quality": quality}


NODES: list[type[Node]] = [HeterodyneUnwrapNode]
