"""How well the model predicts the printer: each layer's scan against the model's prediction.

Before layer k the controller reads the heights h (the last scan); it commands u and the
head jets u' (u on the head's drop levels, where it has them). The model predicts the layer
it will print, ĥ = 𝒜 h + ℬ u' (one layer of eq. 6, in mm and pL). The scan after the layer
then shows what the model missed: e = scan − ĥ, the printer's physics the model does not
have plus the scanner's noise. Two figures per layer:

* ``rms_um`` — the RMS of e over the bed, in µm;
* ``share`` — ‖e‖ / ‖ĥ − h‖: the error against the layer the model predicted. A model that
  fits the printer leaves the droplets' own variation and the noise (a few per cent on
  the emulator); a wrong flowability or droplet volume leaves tens of per cent.

Above :data:`MISMATCH` the job warns that the model does not match the printer.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from inkjet.mpc.job_model import ControlModel

log = logging.getLogger("inkjet.model.flow")

MISMATCH = 0.4
"""``share`` above which a layer's scan says that the model does not match the printer: the
default emulator, whose flow is 1.2× the model's, settles at about 25 % over tens of layers."""


@dataclass(frozen=True)
class LayerFit:
    """The model's one-step prediction of a printed layer against its scan."""

    rms_um: float
    share: float

    @property
    def mismatched(self) -> bool:
        return self.share > MISMATCH

    def warning(self, layer: int) -> str:
        """What the operator is told when the layer's scan and the model disagree."""
        return (
            f"layer {layer}: the scan is {self.share:.0%} of the layer away from the model's "
            f"prediction (RMS {self.rms_um:.2f} µm; above {MISMATCH:.0%} the model does not "
            "match the printer): the job's model (model.flowability, volume_gain, "
            "droplet_width) is not this printer's; fit it with `inkjet calibrate JOB.yaml "
            "--out CALIBRATED.yaml`, or print with model.adapt: true"
        )


def layer_fit(
    model: ControlModel, before: np.ndarray, pattern: np.ndarray, scan: np.ndarray
) -> LayerFit:
    """The fit of layer ``pattern`` (the command, pL by node) printed on ``before`` (mm)."""
    predicted = model.predict(before, model.jetted(pattern))
    error = np.linalg.norm(scan - predicted)
    growth = np.linalg.norm(predicted - before)
    rms_um = float(error / np.sqrt(scan.size) * 1e3)
    return LayerFit(rms_um, float(error / growth) if growth > 0 else 0.0)


def checked_fit(
    model: ControlModel, before: np.ndarray, pattern: np.ndarray, scan: np.ndarray, layer: int
) -> LayerFit:
    """:func:`layer_fit`, logged: a warning where the model does not match the printer."""
    fit = layer_fit(model, before, pattern, scan)
    if fit.mismatched:
        log.warning("%s", fit.warning(layer))
    else:
        log.info("layer %d: model error %.0f%% of the layer (RMS %.2f µm)", layer,
                 100 * fit.share, fit.rms_um)  # fmt: skip
    return fit
