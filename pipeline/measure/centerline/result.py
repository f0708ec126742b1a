"""What extraction returns: the :class:`Centerline` (points, standard errors, flags) and the rejected :class:`Candidate` segments."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Flag bits in the centerline CSV.
FLAG_SATURATED = 1        # saturated core left out, flanks fitted


FLAG_NEAR_BRANCH = 2      # another branch of the beam within the window (pixels split between them)


FLAG_BRIDGE = 4           # initial position bridged a gap in the detected ridge (or ran on past its end)


FLAG_FIT_FAILED = 8       # too few pixels or a singular fit


FLAG_OUTLIER = 16         # fitted centre/width/amplitude implausible


FLAG_MASKED = 32          # inside a masked region (marker, white-saturated spot)


FLAG_OVERLAP = 64         # branches closer than 2.5 sigma: the two profiles cannot be separated


FLAG_PREDICTED = 128      # not measured: predicted across a short gap from the measured curve on both sides


FLAG_UNRESOLVED = 256     # the guide predicts the image cannot localise the beam here (its streaks cross or crowd it, the glass cuts it at a bounce tip)


#: A point with any of these flags is not a measurement; the fit stage must skip it.
FLAG_INVALID = FLAG_FIT_FAILED | FLAG_OUTLIER | FLAG_MASKED | FLAG_OVERLAP | FLAG_UNRESOLVED


FLAG_NAMES = {FLAG_SATURATED: "saturated_core_flank_fit", FLAG_NEAR_BRANCH: "near_other_branch",
              FLAG_BRIDGE: "bridged_gap", FLAG_FIT_FAILED: "fit_failed", FLAG_OUTLIER: "outlier",
              FLAG_MASKED: "masked", FLAG_OVERLAP: "branches_overlap",
              FLAG_PREDICTED: "predicted_across_gap", FLAG_UNRESOLVED: "streaks_unresolved"}


# =================================================================================================
# results
# =================================================================================================
@dataclass
class Candidate:
    """A ridge segment found in the image (work-resolution points scaled to full-resolution px)."""

    points: np.ndarray
    length: float
    intensity: float
    snr: float
    width: float
    reason: str = ""
    purity: float = float("nan")  # colour excess / laser-channel brightness of the ridge (1: pure laser colour)
    kept: bool = False  # inside an extract.keep polygon: the beam, whatever the rules and the guide say


@dataclass
class Centerline:
    """An extracted beam centerline, one row per point in beam order from the entry."""

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    x_undist: np.ndarray
    y_undist: np.ndarray
    sigma_perp: np.ndarray
    sigma_x: np.ndarray
    sigma_y: np.ndarray
    sigma_x_undist: np.ndarray
    sigma_y_undist: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    width: np.ndarray
    intensity: np.ndarray
    flags: np.ndarray
    candidates: list[Candidate] = field(default_factory=list)
    masks: list[tuple[str, np.ndarray]] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def valid(self) -> np.ndarray:
        """Rows that are measurements: no invalidating flag, not predicted across a gap."""
        return (self.flags & (FLAG_INVALID | FLAG_PREDICTED)) == 0

    @property
    def predicted(self) -> np.ndarray:
        """Rows predicted across a short gap (``FLAG_PREDICTED``): they keep the curve in one piece
        for a person and the overlay, but are not data (a fit must not count them again)."""
        return ((self.flags & FLAG_PREDICTED) != 0) & ((self.flags & FLAG_INVALID) == 0)

    def xy(self, valid_only: bool = True) -> np.ndarray:
        m = self.valid if valid_only else np.ones(len(self.x), bool)
        return np.column_stack([self.x[m], self.y[m]])

    COLUMNS = ("index", "s_px", "x_px", "y_px", "x_undist_px", "y_undist_px", "sigma_x_px", "sigma_y_px",
               "sigma_perp_px", "sigma_x_undist_px", "sigma_y_undist_px", "normal_x", "normal_y",
               "width_px", "intensity", "flags")

    def rows(self) -> np.ndarray:
        return np.column_stack([np.arange(len(self.x)), self.s, self.x, self.y, self.x_undist, self.y_undist,
                                self.sigma_x, self.sigma_y, self.sigma_perp, self.sigma_x_undist,
                                self.sigma_y_undist, self.nx, self.ny, self.width, self.intensity, self.flags])
