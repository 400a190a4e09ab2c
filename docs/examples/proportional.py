"""A proportional controller: the open-loop pattern plus a gain times the scan's shortfall."""

import numpy as np
from inkjet.mpc.job_model import ControlModel
from inkjet.printing.controllers import LayerPlan


class Proportional:
    gain = 0.5  # nominal droplets per layer height missing

    def __init__(self, model: ControlModel) -> None:
        self.model = model

    def plan(self, measured: np.ndarray, layer: int) -> LayerPlan:
        m, c = self.model, self.model.job.controller
        inputs = m.layer_inputs(measured, layer)  # scan h_L, references r_0…r_N, ū
        shortfall = (inputs.references[0] - inputs.scan) / m.layer_height
        pattern = inputs.u_ref[0] + self.gain * shortfall * m.job.nominal_volume_pl
        pattern = np.clip(pattern, c.v_min_pl, c.v_max_pl)
        return LayerPlan(pattern, seconds=0.0, iterations=0, converged=True)
