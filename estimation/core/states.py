"""Per-pixel estimation flags, as stored in the `flags` channel of params.exr (uint32).

bits 0-3: the pixel's overall state, the worse of its diffuse and specular states;
bits 4-7: the diffuse (rho_d) state; bits 8-11: the specular (rho_s, sigma) state;
bits 16 and up: notes. A state is one of the values below.
"""

from __future__ import annotations

import numpy as np

NO_SURFACE = 0           # the camera ray missed, or the range pixel is unusable (hole, spike)
ESTIMATED = 1            # determined by this pixel's own observations
WINDOW_FILLED = 2        # mean of estimated neighbours in the W x W window (paper 3.2)
COLUMN_INTERPOLATED = 3  # linear interpolation along the image column (paper 3.2)
NOT_ESTIMABLE = 4        # nothing to estimate or fill from; values are placeholders

STATE_NAMES = {NO_SURFACE: "no surface", ESTIMATED: "estimated", WINDOW_FILLED: "window-filled",
               COLUMN_INTERPOLATED: "column-interpolated", NOT_ESTIMABLE: "not estimable"}

NOTE_SPECULAR_NOT_DETECTED = 1 << 16   # the specular signal is below the noise: rho_s = 0, sigma a default
NOTE_ILL_CONDITIONED = 1 << 17         # the specular system was ill-conditioned or inconsistent with noise
NOTE_CLIPPED_EXCLUDED = 1 << 18        # a saturated observation was left out
NOTE_DIVERGED = 1 << 19                # an interreflection solve could not be trusted here
NOTE_MISFIT = 1 << 20                  # the model does not explain the observations within the noise
NOTE_LOW_NORMAL_CONFIDENCE = 1 << 21   # the range scan's normal here is unsure (a crease, a depth edge, a spike)
NOTE_LOBE_FROM_NEIGHBOURS = 1 << 22    # rho_d from the pixel's own observations with its neighbours' lobe
NOTE_LOBE_OF_MATERIAL = 1 << 23        # the lobe is its material's (albedo cluster's median), not a neighbour's
NOTE_NAMES = {NOTE_SPECULAR_NOT_DETECTED: "specular not detected", NOTE_ILL_CONDITIONED: "ill-conditioned",
              NOTE_CLIPPED_EXCLUDED: "clipped observation excluded", NOTE_DIVERGED: "interreflection untrusted",
              NOTE_MISFIT: "model misfit", NOTE_LOW_NORMAL_CONFIDENCE: "low normal confidence",
              NOTE_LOBE_FROM_NEIGHBOURS: "lobe from neighbours", NOTE_LOBE_OF_MATERIAL: "lobe of its material"}


def pack_flags(diffuse: np.ndarray, specular: np.ndarray, notes: np.ndarray) -> np.ndarray:
    """Combine diffuse and specular states and note bits into the stored flag word."""
    d = np.asarray(diffuse, np.uint32)
    s = np.asarray(specular, np.uint32)
    overall = np.where((d == NO_SURFACE) | (s == NO_SURFACE), NO_SURFACE, np.maximum(d, s)).astype(np.uint32)
    return overall | (d << 4) | (s << 8) | np.asarray(notes, np.uint32)


def overall_state(flags: np.ndarray) -> np.ndarray:
    """The overall state (bits 0-3)."""
    return np.asarray(flags, np.uint32) & 0xF


def diffuse_state(flags: np.ndarray) -> np.ndarray:
    """The diffuse state (bits 4-7)."""
    return (np.asarray(flags, np.uint32) >> 4) & 0xF


def specular_state(flags: np.ndarray) -> np.ndarray:
    """The specular state (bits 8-11)."""
    return (np.asarray(flags, np.uint32) >> 8) & 0xF
