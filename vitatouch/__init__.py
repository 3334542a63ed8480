"""VitaTouch: a vision-tactile-language model for inspection, and the tactile optics under it.

Subpackages:
    tactile: sensor specs, rendering, calibration, reconstruction and capture (millimetres).
    sim: VitaSim, the paired RGB + tactile data generator with ground truth.
"""

__version__ = "0.1.0"
